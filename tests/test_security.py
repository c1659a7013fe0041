"""Authentication (usrpwd) and the access-control policy, with real Zenoh sessions.

The router here is an in-process session built by ``shared.service.zenoh_config`` exactly as
``flipper-router`` builds it (its user dictionary and the policy of ``shared.security``);
every other session is a client authenticated as one identity, as the services and the
operator tools are. A denied message raises nothing at its sender (ZENOH.md), so each
denial is checked by what reaches a receiver, always beside a positive control: the
allowed identity's message on the same key does arrive, so a broken route cannot pass for
a denial. The expectations below are written from the issue's contract, not from the
policy table, so the table is what is tested.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared.cli import main as flipper
from shared.demo import free_port, local_env
from shared.deployment import IDENTITIES, DeploymentError, load_deployment
from shared.keys import Keys
from shared.security import (
    SERVICE_USE,
    access_control,
    init_credentials,
    password_file,
    policy_table,
    security_env,
    users_file,
)
from shared.service import QueryServer, open_session, zenoh_config
from tests.system_harness import Collector, rerun_if_host_froze, wait_for

log = logging.getLogger("test_security")

# who may put each data key (the contract)
WRITERS: dict[str, set[str]] = {
    "servo/command": {"follower"},
    "servo/state": {"servo_driver"},
    "tracker/pose": {"tracker_bridge"},
    "map/elevation": {"mapper"},
    "map/inflated": {"mapper"},
    "map/patch": {"operator"},
    "follower/stop": {"operator", "follower"},
    "follower/status": {"follower"},
    "sim/mocap": {"sim"},
    "sim/joints/state": {"sim"},
    "sim/joints/command": {"servo_driver"},
}
# who may answer each queryable, and who may ask it
ANSWERERS: dict[str, set[str]] = {
    "plan": {"planner"},
    "map/elevation": {"mapper"},
    "map/inflated": {"mapper"},
    "follower/execute": {"follower"},
}
ASKERS: dict[str, set[str]] = {
    "plan": set(IDENTITIES),
    "map/elevation": set(IDENTITIES),
    "map/inflated": set(IDENTITIES),
    "follower/execute": {"operator"},
}
SERVICES = (
    "router",
    "mapper",
    "planner",
    "tracker_bridge",
    "follower",
    "servo_driver",
    "sim",
    "recorder",
)
TRIES = 5  # denied attempts per identity, per way of sending, per key


@dataclass
class Net:
    cfg: Any
    keys: Keys
    creds: Path
    stack: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)
    denied: int = 0  # unauthorised attempts made in this test

    def open(self, identity: str) -> zenoh.Session:
        s = zenoh.open(zenoh_config(self.cfg, identity=identity))
        self.stack.callback(s.close)
        return s

    def key(self, suffix: str) -> str:
        return f"{self.keys.prefix}/{suffix}"


def _cfg(creds: Path, port: int, **extra: str) -> Any:
    return load_deployment(None, environ={**local_env(port), **security_env(creds), **extra})


@contextlib.contextmanager
def _router(cfg: Any) -> Iterator[zenoh.Session]:
    conf = zenoh_config(cfg, mode="router", connect=[], listen=cfg.zenoh.router_listen)
    with zenoh.open(conf) as router:
        yield router


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("security") / "creds"
    init_credentials(d)
    return d


@pytest.fixture(scope="module")
def router_port(creds: Path) -> Iterator[int]:
    port = free_port()
    with _router(_cfg(creds, port)):
        yield port


@pytest.fixture
def net(creds: Path, router_port: int) -> Iterator[Net]:
    n = Net(_cfg(creds, router_port), Keys("flipper"), creds)
    with n.stack:
        yield n


# ---------------------------------------------------------------------------------------------
# the policy document and the deployment section (no sessions)


def test_policy_is_default_deny_and_accepted_by_zenoh() -> None:
    for sim in (True, False):
        acl = access_control("robots/alpha", sim)
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert all(r["permission"] == "allow" for r in acl["rules"])
        keys = {k for r in acl["rules"] for k in r["key_exprs"]}
        assert all(k.startswith("robots/alpha/") for k in keys)
        assert all("**" not in k for k in keys), "no wildcard beyond alive/*"
        assert any("/sim/" in k for k in keys) is sim
        users = {u for s in acl["subjects"] for u in s["usernames"]}
        assert users == set(IDENTITIES) - ({"sim"} if not sim else set())
        conf = zenoh.Config()
        conf.insert_json5("access_control", json.dumps(acl))  # zenoh's own schema check
        assert json.loads(conf.get_json("access_control"))["default_permission"] == "deny"


def test_policy_covers_every_key_of_the_contract() -> None:
    k = Keys("flipper")
    contract = {
        getattr(k, name)
        for name in dir(Keys)
        if isinstance(getattr(Keys, name, None), property) and name != "alive_all"
    }
    table = policy_table("flipper", True)
    granted = {key for grants in table.values() for g in grants for key in g.keys}
    assert contract <= granted, contract - granted
    # each service's token is its own, and only its own; the operator declares none
    for ident, grants in table.items():
        own = {
            key
            for g in grants
            if g.flows == ("ingress",) and "liveliness_token" in g.messages
            for key in g.keys
        }
        assert own == ({k.alive(ident)} if ident in SERVICES else set()), ident


def test_what_each_service_does_is_allowed() -> None:
    """``SERVICE_USE`` (read from the services' code) stays within what the policy gives."""
    table = policy_table("flipper", True)

    def allowed(ident: str, message: str, flow: str, key: str) -> bool:
        return any(
            message in g.messages and flow in g.flows and key in g.keys
            for g in table["*"] + table[ident]
        )

    for ident, use in SERVICE_USE.items():
        for s in use.puts + use.sim_puts:
            assert allowed(ident, "put", "ingress", f"flipper/{s}"), (ident, s)
        for s in use.subscribes + use.sim_subscribes:
            assert allowed(ident, "declare_subscriber", "ingress", f"flipper/{s}"), (ident, s)
        for s in use.queries:
            assert allowed(ident, "query", "ingress", f"flipper/{s}"), (ident, s)
        for s in use.answers:
            assert allowed(ident, "declare_queryable", "ingress", f"flipper/{s}"), (ident, s)
            assert allowed(ident, "reply", "ingress", f"flipper/{s}"), (ident, s)
        if use.reads_liveliness:
            assert allowed(ident, "liveliness_query", "ingress", "flipper/alive/*")


def test_security_section_is_validated(tmp_path: Path) -> None:
    env = {"FLIPPER_SECURITY__MODE": "usrpwd"}
    with pytest.raises(DeploymentError, match="needs credentials"):
        load_deployment(None, environ=env)
    missing = tmp_path / "nowhere"
    with pytest.raises(DeploymentError, match="nowhere.*does not exist"):
        load_deployment(None, environ={**env, "FLIPPER_SECURITY__CREDENTIALS": str(missing)})
    d = tmp_path / "c"
    init_credentials(d)
    ok = security_env(d)
    assert load_deployment(None, environ=ok).security.mode == "usrpwd"
    with pytest.raises(DeploymentError, match="cannot link routers"):
        load_deployment(None, environ={**ok, "FLIPPER_ZENOH__ROUTER_CONNECT": '["tcp/x:1"]'})
    with pytest.raises(DeploymentError, match="zenoh.mode"):
        load_deployment(None, environ={**ok, "FLIPPER_ZENOH__MODE": "peer"})
    with pytest.raises(DeploymentError, match="identity 'intruder'"):
        load_deployment(None, environ={**ok, "FLIPPER_SECURITY__IDENTITY": "intruder"})
    # a missing or too open credentials file: named, at configuration time
    cfg = load_deployment(None, environ=ok)
    password_file(d, "mapper").unlink()
    with pytest.raises(DeploymentError, match=r"mapper\.password does not exist"):
        zenoh_config(cfg, identity="mapper")
    os.chmod(password_file(d, "planner"), 0o644)
    with pytest.raises(DeploymentError, match=r"planner\.password is readable by others"):
        zenoh_config(cfg, identity="planner")
    users_file(d).unlink()
    with pytest.raises(DeploymentError, match=r"users\.txt does not exist"):
        zenoh_config(cfg, mode="router")
    # mode none (the default) adds nothing
    plain = json.loads(zenoh_config(load_deployment(None, environ={})).get_json("transport"))
    assert plain["auth"]["usrpwd"] == {"user": None, "password": None, "dictionary_file": None}
    assert (
        json.loads(
            zenoh_config(load_deployment(None, environ={}), mode="router").get_json(
                "access_control"
            )
        )["enabled"]
        is False
    )


def test_security_init_writes_private_credentials(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = tmp_path / "creds"
    deployment = tmp_path / "robot.toml"
    # the file may name the directory before it exists
    deployment.write_text(
        f'[zenoh]\nprefix = "robots/alpha"\n[security]\nmode = "usrpwd"\ncredentials = "{d}"\n',
        encoding="utf-8",
    )
    with pytest.raises(DeploymentError, match="does not exist"):
        load_deployment(deployment, environ={})
    assert flipper(["security", "init", str(d), "--config", str(deployment)]) == 0
    out = capsys.readouterr().out
    assert f'[security]\nmode = "usrpwd"\ncredentials = "{d.resolve()}"' in out
    assert "robots/alpha" in out and "simulated" in out
    assert load_deployment(deployment, environ={}).security.credentials == str(d)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    users = dict(
        line.split(":", 1) for line in users_file(d).read_text(encoding="utf-8").splitlines()
    )
    assert set(users) == set(IDENTITIES)
    for ident in IDENTITIES:
        f = password_file(d, ident)
        assert stat.S_IMODE(f.stat().st_mode) == 0o600
        assert f.read_text(encoding="utf-8").strip() == users[ident]
        assert len(users[ident]) >= 32
    assert stat.S_IMODE(users_file(d).stat().st_mode) == 0o600
    assert len(set(users.values())) == len(users)
    # never overwritten silently
    assert flipper(["security", "init", str(d)]) == 2
    assert "already has credentials" in capsys.readouterr().err
    assert flipper(["security", "init", str(d), "--force"]) == 0
    assert password_file(d, "mapper").read_text(encoding="utf-8").strip() != users["mapper"]


def test_a_service_without_its_password_file_is_a_configuration_error(tmp_path: Path) -> None:
    d = tmp_path / "creds"
    init_credentials(d)
    password_file(d, "mapper").unlink()
    exe = Path(sys.executable).parent
    env = {**os.environ, **local_env(free_port()), **security_env(d)}
    r = subprocess.run(
        [str(exe / "flipper-mapper")], capture_output=True, text=True, env=env, timeout=60
    )
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "bad configuration" in r.stderr and "mapper.password does not exist" in r.stderr
    assert "Traceback" not in r.stderr
    # the operator's commands name it too (exit 1, as for an unreachable router)
    r = subprocess.run(
        [str(exe / "flipper"), "stop"], capture_output=True, text=True, env=env, timeout=60
    )
    assert r.returncode == 1 and "cannot open the zenoh session" in r.stderr, r.stderr
    password_file(d, "operator").unlink()
    r = subprocess.run(
        [str(exe / "flipper"), "stop"], capture_output=True, text=True, env=env, timeout=60
    )
    assert r.returncode == 1 and "operator.password does not exist" in r.stderr, r.stderr


# ---------------------------------------------------------------------------------------------
# authentication: refused at open


def _unauthenticated(cfg: Any, user: str | None, password: str | None) -> zenoh.Config:
    conf = zenoh_config(load_deployment(None, environ=local_env(_port_of(cfg))))
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


def _port_of(cfg: Any) -> int:
    return int(cfg.zenoh.connect[0].rsplit(":", 1)[1])


def test_refused_without_the_right_credentials(net: Net, tmp_path: Path) -> None:
    other = tmp_path / "other-deployment"
    init_credentials(other)
    right = password_file(net.creds, "mapper").read_text(encoding="utf-8").strip()
    cases = {
        "no credentials": (None, None),
        "wrong password": ("mapper", right + "x"),
        "another deployment's password": (
            "mapper",
            password_file(other, "mapper").read_text(encoding="utf-8").strip(),
        ),
        "unknown user": ("intruder", right),
        "another identity's password": ("planner", right),
    }
    for what, (user, pw) in cases.items():
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(_unauthenticated(net.cfg, user, pw)).close()
        assert time.monotonic() - t0 < 3.0, f"{what}: not refused fast"
    # the project's opener says why it may have failed
    with pytest.raises(RuntimeError, match="refused the credentials of 'mapper'"):
        open_session(_unauthenticated(net.cfg, "mapper", "nope"), "test")
    # and the right one opens
    net.open("mapper")


# ---------------------------------------------------------------------------------------------
# access control with real sessions


def _payloads(c: Collector) -> list[bytes]:
    return [p for _, p in c.snapshot()]


def test_only_the_contract_writers_put(net: Net) -> None:
    """Every identity puts every data key (session.put and a declared publisher); only the
    contract's writers reach a subscriber. The first case is the issue's: "mapper" puts
    servo/command and the servo driver never sees it, while the follower's put arrives."""
    reader = net.open("servo_driver")
    senders = {i: net.open(i) for i in IDENTITIES}
    publishers: dict[tuple[str, str], zenoh.Publisher] = {}
    for suffix, writers in WRITERS.items():
        key = net.key(suffix)
        got = Collector(reader, key)
        net.stack.callback(got.close)
        first = sorted(writers)[0]

        # the route is up: the allowed writer's put arrives (positive control)
        def probe(key: str = key, first: str = first, got: Collector = got) -> bool:
            senders[first].put(key, b"ok:probe")
            return b"ok:probe" in _payloads(got)

        wait_for(probe, 5, f"{first}'s put on {suffix}", period=0.05)
        for ident in IDENTITIES:
            if ident in writers:
                continue
            pub = senders[ident].declare_publisher(key)
            publishers[(ident, suffix)] = pub
            for i in range(TRIES):
                senders[ident].put(key, f"denied:{ident}:{i}".encode())
                pub.put(f"denied:{ident}:pub:{i}".encode())
                net.denied += 2
        for w in writers:
            senders[w].put(key, f"ok:{w}".encode())

        def arrived(got: Collector = got, writers: set[str] = writers) -> bool:
            return all(f"ok:{w}".encode() in _payloads(got) for w in writers)

        wait_for(arrived, 5, f"the writers' puts on {suffix}")
        time.sleep(0.2)  # anything a denied sender got through would be here by now
        leaked = [p for p in _payloads(got) if p.startswith(b"denied")]
        assert leaked == [], f"{suffix}: {leaked[:3]}"
    for (ident, suffix), pub in publishers.items():
        # a denied writer is not even told that anyone subscribes
        assert not pub.matching_status.matching, (ident, suffix)  # type: ignore[attr-defined]
    log.info("puts: %d unauthorised attempts, none arrived", net.denied)
    assert net.denied == 2 * TRIES * sum(len(IDENTITIES) - len(w) for w in WRITERS.values())


def _answer(session: zenoh.Session, key: str, who: str, seen: list[str]) -> QueryServer:
    def handle(query: zenoh.Query) -> None:
        seen.append(who)
        query.reply(key, who.encode())

    return QueryServer(
        session,
        key,
        handle,
        workers=1,
        log=log,
        internal_reply=lambda m: m.encode(),
    )


def _ask(session: zenoh.Session, key: str, timeout: float = 1.0) -> list[str]:
    out = []
    for r in session.get(
        key,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
    ):
        if r.ok is not None:
            out.append(r.ok.payload.to_string())
        else:
            assert r.err is not None
            out.append("err:" + r.err.payload.to_string())
    return out


def test_only_the_contract_answers_and_asks(net: Net) -> None:
    """Every identity declares a queryable on plan, the maps and follower/execute; only the
    contract's answerers are ever asked (a second session "planner" by the operator cannot
    answer plan). Every identity asks each; only the contract's askers get a reply (a
    stranger cannot start a run)."""
    for suffix, answerers in ANSWERERS.items():
        key = net.key(suffix)
        seen: list[str] = []
        servers = []
        for ident in sorted(answerers) + sorted(set(IDENTITIES) - answerers):
            servers.append(_answer(net.open(ident), key, ident, seen))
        for s in servers:
            net.stack.callback(s.close)
        askers = {i: net.open(i) for i in IDENTITIES}
        allowed = sorted(ASKERS[suffix])

        # the route is up: an allowed asker gets the rightful answer (positive control)
        def answered(key: str = key, asker: zenoh.Session = askers[allowed[0]]) -> list[str]:
            return _ask(asker, key, 0.5)

        wait_for(answered, 5, f"an answer on {suffix}", period=0.05)
        for ident in IDENTITIES:
            replies = _ask(askers[ident], key)
            if ident in ASKERS[suffix]:
                assert sorted(replies) == sorted(answerers), (suffix, ident, replies)
            else:
                net.denied += 1
                assert replies == [], (suffix, ident, replies)
        net.denied += len(IDENTITIES) - len(answerers)  # the fake queryables
        assert set(seen) == answerers, (suffix, sorted(set(seen)))
        # every allowed asker's query (and the probe) reached each rightful answerer once
        assert len(seen) == (len(ASKERS[suffix]) + 1) * len(answerers), (suffix, len(seen))
    log.info("queries: %d unauthorised queryables and queries, none answered", net.denied)


def test_each_service_declares_only_its_own_token(net: Net) -> None:
    """Every identity in turn declares the tokens of every service; the others see only the
    identity's own (the operator: none), so nobody can fake alive/planner."""
    observer = net.open("operator")
    names = SERVICES

    def visible() -> set[str]:
        got = observer.liveliness().get(net.keys.alive_all, timeout=1.0)
        return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in got if r.ok is not None}

    assert visible() == set()
    for ident in IDENTITIES:
        s = zenoh.open(zenoh_config(net.cfg, identity=ident))
        try:
            tokens = [s.liveliness().declare_token(net.keys.alive(n)) for n in names]
            net.denied += len(names) - (ident in names)
            if ident in names:
                wait_for(lambda: ident in visible(), 5, f"alive/{ident}")  # noqa: B023
            else:
                time.sleep(0.3)
            assert visible() == ({ident} if ident in names else set()), ident
            for t in tokens:
                t.undeclare()
        finally:
            s.close()
        wait_for(lambda: visible() == set(), 5, f"{ident}'s tokens gone")
    log.info("tokens: %d unauthorised tokens, none visible", net.denied)


def test_anyone_authenticated_reads_state_and_queries_plans(net: Net) -> None:
    follower = net.open("follower")
    planner = net.open("planner")
    seen: list[str] = []
    server = _answer(planner, net.keys.plan, "planner", seen)
    net.stack.callback(server.close)
    token = planner.liveliness().declare_token(net.keys.alive("planner"))
    net.stack.callback(token.undeclare)
    readers = {i: net.open(i) for i in IDENTITIES}
    collectors = {i: Collector(s, net.keys.follower_status) for i, s in readers.items()}
    for c in collectors.values():
        net.stack.callback(c.close)

    def everyone_has_status() -> bool:
        follower.put(net.keys.follower_status, b"status")
        return all(_payloads(c) for c in collectors.values())

    wait_for(everyone_has_status, 5, "follower/status at every identity", period=0.05)
    for ident, s in readers.items():
        assert _ask(s, net.keys.plan) == ["planner"], ident
        alive = s.liveliness().get(net.keys.alive_all, timeout=1.0)
        assert [str(r.ok.key_expr) for r in alive if r.ok] == [net.keys.alive("planner")]


def test_no_sim_keys_outside_simulation(creds: Path) -> None:
    port = free_port()
    cfg = _cfg(creds, port, FLIPPER_SECURITY__SIMULATED="false")
    with _router(cfg), contextlib.ExitStack() as stack:

        def open_(ident: str) -> zenoh.Session:
            s = zenoh.open(zenoh_config(cfg, identity=ident))
            stack.callback(s.close)
            return s

        k = Keys("flipper")
        follower, reader = open_("follower"), open_("operator")
        sim, driver = open_("sim"), open_("servo_driver")
        status = Collector(reader, k.follower_status)
        sim_status = Collector(sim, k.follower_status)
        mocap = Collector(reader, k.sim_mocap)
        joints = Collector(sim, k.sim_joints_command)
        for c in (status, sim_status, mocap, joints):
            stack.callback(c.close)
        wait_for(
            lambda: (follower.put(k.follower_status, b"s"), _payloads(status))[1],
            5,
            "the follower's status",
            period=0.05,
        )
        for i in range(TRIES):
            sim.put(k.sim_mocap, f"denied:{i}".encode())
            driver.put(k.sim_joints_command, f"denied:{i}".encode())
        follower.put(k.follower_status, b"last")
        wait_for(lambda: b"last" in _payloads(status), 5, "the last status")
        time.sleep(0.2)
        assert _payloads(mocap) == [] and _payloads(joints) == []
        assert _payloads(sim_status) == [], "the sim identity reads nothing here"
        tok = sim.liveliness().declare_token(k.alive("sim"))
        time.sleep(0.3)
        assert [r for r in reader.liveliness().get(k.alive_all, timeout=1.0) if r.ok] == []
        tok.undeclare()


# ---------------------------------------------------------------------------------------------
# the whole simulated stack with usrpwd on


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.xdist_group("realtime")
@rerun_if_host_froze
def test_simulated_stack_runs_with_usrpwd(tmp_path: Path) -> None:
    from shared.client import ClientError, client_session, execute, plan
    from shared.codec import decode
    from shared.messages import ErrorReply, ExecuteRequest, FollowerStatus, PlanRequest
    from tests.system_harness import ALL, assert_run_done, stack

    creds = tmp_path / "creds"
    init_credentials(creds)
    sections = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}}
    t0 = time.monotonic()
    with stack(ALL, env=security_env(creds), sections=sections) as st:
        assert st.cfg.security.mode == "usrpwd"
        for name in ALL:
            assert st.alive(name), name
        assert "usrpwd as follower" in st.output.text()
        k = st.keys
        status = Collector(st.session, k.follower_status)
        try:
            first = decode(wait_for(status.snapshot, 5, "a status")[-1][1], FollowerStatus)
            assert first.position is not None
            x, y = first.position[0], first.position[1]
            # a stranger (an authenticated service identity) cannot start a run
            with client_session(st.cfg, identity="planner") as stranger:
                req = ExecuteRequest(request=PlanRequest(start=(x, y), goal=(x + 0.2, y)))
                with pytest.raises(ClientError, match="no reply"):
                    execute(stranger, k, req, timeout=1.0)
            reply = plan(st.session, k, PlanRequest(start=(x, y), goal=(x + 0.2, y)), 30.0)
            assert not isinstance(reply, ErrorReply), reply
            ex = execute(st.session, k, ExecuteRequest(plan=reply.plan_document()), 30.0)
            assert not isinstance(ex, ErrorReply), ex

            def ended() -> FollowerStatus | None:
                s = decode(status.snapshot()[-1][1], FollowerStatus)
                return s if s.run_id == ex.run_id and s.state in ("done", "stopped") else None

            wait_for(ended, 40, "the run's end", period=0.05)
            assert_run_done(st, status.snapshot(), ex.run_id)
        finally:
            status.close()
        assert st.launcher.dead() == []
    assert time.monotonic() - t0 < 60
