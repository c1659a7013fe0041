"""Authentication (mutual TLS and usrpwd) and the access-control policy, with real Zenoh
sessions.

The router here is an in-process session built by ``shared.service.zenoh_config`` exactly as
``flipper-router`` builds it (its certificate or user dictionary, and the policy of
``shared.security``); every test that uses ``net`` runs under both modes;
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

from shared.certificates import (
    ca_file,
    cert_file,
    init_certificates,
    issue,
    key_file,
    make_ca,
)
from shared.cli import main as flipper
from shared.demo import free_port, local_env
from shared.deployment import IDENTITIES, DeploymentError, load_deployment
from shared.keys import Keys
from shared.security import (
    SERVICE_USE,
    access_control,
    deployment_lines,
    init_credentials,
    password_file,
    policy_table,
    security_env,
    users_file,
)
from shared.service import QueryServer, open_session, zenoh_config
from tests.system_harness import Collector, rerun_if_host_froze, wait_for

log = logging.getLogger("test_security")

# who may put each data key (the issue's contract)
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


MODES = ("mtls", "usrpwd")


@dataclass(frozen=True)
class Creds:
    mode: str
    dir: Path


@dataclass
class Net:
    cfg: Any
    keys: Keys
    creds: Path
    mode: str
    stack: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)
    denied: int = 0  # unauthorised attempts made in this test

    def open(self, identity: str) -> zenoh.Session:
        s = zenoh.open(zenoh_config(self.cfg, identity=identity))
        self.stack.callback(s.close)
        return s

    def key(self, suffix: str) -> str:
        return f"{self.keys.prefix}/{suffix}"

    def relays(self) -> set[str]:
        """Who relays everything: under mtls the router identity, for linked routers (each
        router judges its own sessions; whoever holds the router's key can be a router)."""
        return {"router"} if self.mode == "mtls" else set()


def _cfg(creds: Creds, port: int, **extra: str) -> Any:
    env = {
        **local_env(port, tls=creds.mode == "mtls"),
        **security_env(creds.dir, creds.mode),
        **extra,
    }
    return load_deployment(None, environ=env)


def _init(mode: str, d: Path) -> Creds:
    if mode == "mtls":
        init_certificates(d, IDENTITIES)
    else:
        init_credentials(d)
    return Creds(mode, d)


@contextlib.contextmanager
def _router(cfg: Any) -> Iterator[zenoh.Session]:
    conf = zenoh_config(cfg, mode="router", connect=[], listen=cfg.zenoh.router_listen)
    with zenoh.open(conf) as router:
        yield router


@pytest.fixture(scope="module", params=MODES)
def creds(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Creds:
    return _init(request.param, tmp_path_factory.mktemp("security") / "creds")


@pytest.fixture(scope="module")
def router_port(creds: Creds) -> Iterator[int]:
    port = free_port()
    with _router(_cfg(creds, port)):
        yield port


@pytest.fixture
def net(creds: Creds, router_port: int) -> Iterator[Net]:
    n = Net(_cfg(creds, router_port), Keys("flipper"), creds.dir, creds.mode)
    with n.stack:
        yield n


# ---------------------------------------------------------------------------------------------
# the policy document and the deployment section (no sessions)


@pytest.mark.parametrize("mode", MODES)
def test_policy_is_default_deny_and_accepted_by_zenoh(mode: str) -> None:
    by = "usernames" if mode == "usrpwd" else "cert_common_names"
    for sim in (True, False):
        acl = access_control("robots/alpha", sim, mode)
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert all(r["permission"] == "allow" for r in acl["rules"])
        keys = {k for r in acl["rules"] for k in r["key_exprs"]}
        assert all(k.startswith("robots/alpha/") for k in keys)
        assert all("**" not in k for k in keys), "no wildcard beyond alive/*"
        assert any("/sim/" in k for k in keys) is sim
        users = {u for s in acl["subjects"] for u in s[by]}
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
    init = ["security", "init", "--mode", "usrpwd"]
    assert flipper([*init, str(d), "--config", str(deployment)]) == 0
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
    assert flipper([*init, str(d)]) == 2
    assert "already has credentials" in capsys.readouterr().err
    assert flipper([*init, str(d), "--force"]) == 0
    assert password_file(d, "mapper").read_text(encoding="utf-8").strip() != users["mapper"]


def test_security_init_makes_a_ca_and_a_certificate_per_identity(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The default mode: a CA, and per identity a certificate (common name = the identity,
    signed by the CA, the router's naming its hosts) and a private key (0600)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    d = tmp_path / "pki"
    hosts = ["10.0.0.2", "base.local"]
    args = ["security", "init", str(d), "--days", "30"]
    assert flipper([*args, *(a for h in hosts for a in ("--router-host", h))]) == 0
    out = capsys.readouterr().out
    assert f'mode = "mtls"\ncredentials = "{d.resolve()}"' in out and "10.0.0.2" in out
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate(ca_file(d).read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert stat.S_IMODE((d / "ca.key").stat().st_mode) == 0o600
    serials = set()
    for ident in IDENTITIES:
        cert = x509.load_pem_x509_certificate(cert_file(d, ident).read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if not
        cn = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        assert cn == [ident]
        assert stat.S_IMODE(key_file(d, ident).stat().st_mode) == 0o600
        life = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert 30 <= life.days <= 31, life
        serials.add(cert.serial_number)
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = [str(n.value) for n in sans]
        assert names == (hosts if ident == "router" else [ident]), (ident, names)
    assert len(serials) == len(IDENTITIES)
    assert flipper(args) == 2
    assert "already has credentials" in capsys.readouterr().err
    before = cert_file(d, "mapper").read_bytes()
    assert flipper([*args, "--force"]) == 0
    assert cert_file(d, "mapper").read_bytes() != before
    assert flipper(["security", "init", str(tmp_path / "x"), "--days", "0"]) == 2
    assert "days must be at least 1" in capsys.readouterr().err


def _forge(
    d: Path, identity: str, *, days: int = 30, ago: float = 0.0, ca: Path | None = None
) -> None:
    """Replace ``identity``'s certificate and key in ``d`` by ones signed by the CA whose
    files are in ``ca`` (default: a new CA), issued ``ago`` days ago for ``days``."""
    import datetime as dt

    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    now = dt.datetime.now(dt.UTC) - dt.timedelta(days=ago)
    if ca is None:
        ca_key, ca_cert = make_ca("another CA", 365, now)
    else:
        ca_cert = x509_load(ca_file(ca))
        loaded = serialization.load_pem_private_key((ca / "ca.key").read_bytes(), None)
        assert isinstance(loaded, ec.EllipticCurvePrivateKey)
        ca_key = loaded
    key, cert = issue(ca_key, ca_cert, identity, [identity], days, now)
    cert_file(d, identity).write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_file(d, identity).write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )


def x509_load(path: Path) -> Any:
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def test_mtls_section_is_validated(tmp_path: Path) -> None:
    """Plain endpoints, and every certificate or key that cannot work, are configuration
    errors that name the field or the file, before any session opens."""
    d = _init("mtls", tmp_path / "pki").dir
    tls = {**local_env(free_port(), tls=True), **security_env(d, "mtls")}
    cfg = load_deployment(None, environ=tls)
    assert cfg.security.mode == "mtls"
    with pytest.raises(DeploymentError, match=r"tls/ endpoints: zenoh.connect has tcp/127"):
        load_deployment(None, environ={**tls, "FLIPPER_ZENOH__CONNECT": '["tcp/127.0.0.1:1"]'})
    with pytest.raises(DeploymentError, match=r"zenoh.router_connect has tcp/10.0.0.1:7447"):
        load_deployment(
            None, environ={**tls, "FLIPPER_ZENOH__ROUTER_CONNECT": '["tcp/10.0.0.1:7447"]'}
        )
    # two routers linked: allowed under mtls (both ends present a certificate)
    linked = load_deployment(
        None, environ={**tls, "FLIPPER_ZENOH__ROUTER_CONNECT": '["tls/10.0.0.1:7447"]'}
    )
    assert linked.zenoh.router_connect == ("tls/10.0.0.1:7447",)
    router = json.loads(zenoh_config(cfg, mode="router").get_json("transport/link/tls"))
    assert router["enable_mtls"] is True and router["verify_name_on_connect"] is True
    assert router["listen_certificate"] == str(cert_file(d, "router").resolve())
    acl = json.loads(zenoh_config(cfg, mode="router").get_json("access_control"))
    planner = [x for x in acl["subjects"] if x["id"] == "planner"]
    assert [(x["cert_common_names"], x["usernames"]) for x in planner] == [(["planner"], None)]
    client = json.loads(zenoh_config(cfg, identity="planner").get_json("transport/link/tls"))
    assert client["connect_private_key"] == str(key_file(d, "planner").resolve())
    assert client["listen_certificate"] is None  # a client listens on nothing
    cases = []
    os.chmod(key_file(d, "planner"), 0o644)
    cases.append(("planner", r"planner\.key is readable by others"))
    _forge(d, "mapper")
    cases.append(("mapper", r"mapper\.pem is not signed by the deployment's CA"))
    _forge(d, "follower", ago=40, days=30, ca=d)
    cases.append(("follower", r"follower\.pem expired on"))
    _forge(d, "sim", ago=-2, days=30, ca=d)
    cases.append(("sim", r"sim\.pem is not valid before .*clock"))
    cert_file(d, "recorder").write_bytes(cert_file(d, "operator").read_bytes())
    cases.append(("recorder", r"recorder\.pem is issued to \['operator'\]"))
    key_file(d, "operator").write_bytes(key_file(d, "router").read_bytes())
    cases.append(("operator", r"operator\.key is not the key of"))
    cert_file(d, "tracker_bridge").write_text("not a certificate", encoding="utf-8")
    cases.append(("tracker_bridge", r"tracker_bridge\.pem is not a PEM certificate"))
    cert_file(d, "servo_driver").unlink()
    cases.append(("servo_driver", r"servo_driver\.pem does not exist"))
    for ident, message in cases:
        with pytest.raises(DeploymentError, match=message):
            zenoh_config(cfg, identity=ident)
    ca_file(d).unlink()
    with pytest.raises(DeploymentError, match=r"ca\.pem does not exist"):
        zenoh_config(cfg, mode="router")


def test_the_two_host_files_secure_as_bring_up_says(tmp_path: Path) -> None:
    """compose/robot.toml and base.toml with tls/ endpoints and [security] mtls: both load,
    each router's session gets its certificate and the mtls policy, and with the files'
    tcp/ endpoints left in, the error names the field to change."""
    root = Path(__file__).resolve().parents[1] / "compose"
    d = _init("mtls", tmp_path / "pki").dir
    for name in ("robot.toml", "base.toml"):
        text = (root / name).read_text(encoding="utf-8")
        secured = tmp_path / name
        secured.write_text(
            text.replace('"tcp/', '"tls/') + deployment_lines(d, "mtls"), encoding="utf-8"
        )
        cfg = load_deployment(secured, environ={})
        assert cfg.security.mode == "mtls"
        router = zenoh_config(cfg, mode="router")
        subjects = json.loads(router.get_json("access_control"))["subjects"]
        assert {x["id"] for x in subjects if x["cert_common_names"]} >= {"router", "follower"}
        unsecured = tmp_path / f"plain-{name}"
        unsecured.write_text(text + deployment_lines(d, "mtls"), encoding="utf-8")
        with pytest.raises(DeploymentError, match=r"needs tls/ endpoints: zenoh.connect"):
            load_deployment(unsecured, environ={})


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


@pytest.mark.parametrize("creds", ["usrpwd"], indirect=True)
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


def _tls_client(port: int, d: Path | None, identity: str | None, ca: Path) -> zenoh.Config:
    """A client configuration written by hand (not checked by ``check_identity``): the
    deployment's CA ``ca`` and, unless None, ``identity``'s certificate from ``d``."""
    conf = zenoh_config(load_deployment(None, environ=local_env(port, tls=True)))
    tls = {"root_ca_certificate": str(ca_file(ca)), "enable_mtls": True}
    if d is not None and identity is not None:
        tls["connect_certificate"] = str(cert_file(d, identity))
        tls["connect_private_key"] = str(key_file(d, identity))
    for k, v in tls.items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return conf


@pytest.mark.parametrize("creds", ["mtls"], indirect=True)
def test_refused_without_the_right_certificate(net: Net, tmp_path: Path) -> None:
    """No certificate, another deployment's, or plain TCP: refused at open. A certificate of
    this CA for a name outside the policy opens, and can do nothing."""
    port = _port_of(net.cfg)
    other = _init("mtls", tmp_path / "other").dir
    cases = {
        "no certificate": _tls_client(port, None, None, net.creds),
        "another deployment's certificate": _tls_client(port, other, "mapper", net.creds),
        "another deployment's CA and certificate": _tls_client(port, other, "mapper", other),
        "plain tcp": zenoh_config(load_deployment(None, environ=local_env(port))),
    }
    for what, conf in cases.items():
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
        assert time.monotonic() - t0 < 3.0, f"{what}: not refused fast"
        net.denied += 1
    with pytest.raises(RuntimeError, match="refused the certificate .*mapper.pem"):
        open_session(_tls_client(port, other, "mapper", net.creds), "test")
    # a name the CA signed but the policy does not know: in, and denied everything
    stranger_dir = tmp_path / "stranger"
    stranger_dir.mkdir()
    _forge(stranger_dir, "intruder", ca=net.creds)
    stranger = zenoh.open(_tls_client(port, stranger_dir, "intruder", net.creds))
    net.stack.callback(stranger.close)
    driver, follower = net.open("servo_driver"), net.open("follower")
    got = Collector(driver, net.key("servo/command"))
    net.stack.callback(got.close)
    wait_for(
        lambda: (follower.put(net.key("servo/command"), b"ok"), _payloads(got))[1],
        5,
        "the follower's command",
        period=0.05,
    )
    for i in range(TRIES):
        stranger.put(net.key("servo/command"), f"denied:{i}".encode())
        net.denied += 1
    assert _ask(stranger, net.key("plan")) == []
    follower.put(net.key("servo/command"), b"last")
    wait_for(lambda: b"last" in _payloads(got), 5, "the last command")
    time.sleep(0.2)
    assert [p for p in _payloads(got) if p.startswith(b"denied")] == []
    # and the router is authenticated too: a "router" with an identity's certificate (same
    # CA, but not naming this address) is refused by the client
    fake_port = free_port()
    fake = zenoh_config(
        load_deployment(None, environ=local_env(fake_port, tls=True)),
        mode="router",
        connect=[],
        listen=[f"tls/127.0.0.1:{fake_port}"],
    )
    for k, v in {
        "root_ca_certificate": str(ca_file(net.creds)),
        "enable_mtls": True,
        "listen_certificate": str(cert_file(net.creds, "mapper")),
        "listen_private_key": str(key_file(net.creds, "mapper")),
    }.items():
        fake.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    with zenoh.open(fake):
        victim = _cfg(Creds("mtls", net.creds), fake_port)
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(victim, identity="servo_driver")).close()
        net.denied += 1
    log.info("mtls: %d unauthorised attempts, none got through", net.denied)


@pytest.mark.parametrize("creds", ["mtls"], indirect=True)
def test_two_routers_linked_under_mtls(creds: Creds) -> None:
    """The two-host deployment: the robot's router and the base station's, linked, each
    with the policy. Across the link, what the contract allows flows both ways (the
    operator at the base starts a run on the robot, the follower on the robot asks the
    base's planner, the base sees the robot's status and liveliness) and what it does not
    is dropped (the operator's servo/command, a fake alive/planner from the base)."""
    robot_port, base_port = free_port(), free_port()
    robot = _cfg(creds, robot_port)
    base = _cfg(
        creds, base_port, FLIPPER_ZENOH__ROUTER_CONNECT=json.dumps([f"tls/127.0.0.1:{robot_port}"])
    )
    k = Keys("flipper")
    with contextlib.ExitStack() as stack:
        stack.enter_context(_router(robot))
        rb = zenoh_config(
            base, mode="router", connect=base.zenoh.router_connect, listen=base.zenoh.router_listen
        )
        stack.enter_context(zenoh.open(rb))

        def open_(cfg: Any, ident: str) -> zenoh.Session:
            s = zenoh.open(zenoh_config(cfg, identity=ident))
            stack.callback(s.close)
            return s

        follower, driver = open_(robot, "follower"), open_(robot, "servo_driver")
        operator, planner, mapper = (
            open_(base, "operator"),
            open_(base, "planner"),
            open_(base, "mapper"),
        )
        seen: list[str] = []
        for s, key, who in (
            (follower, k.follower_execute, "follower"),
            (planner, k.plan, "planner"),
        ):
            server = _answer(s, key, who, seen)
            stack.callback(server.close)
        token = planner.liveliness().declare_token(k.alive("planner"))
        stack.callback(token.undeclare)
        wait_for(
            lambda: _ask(operator, k.follower_execute, 0.5) == ["follower"], 10, "execute across"
        )
        assert _ask(follower, k.plan) == ["planner"]
        assert _ask(mapper, k.follower_execute) == []  # only the operator starts runs
        commands = Collector(driver, k.servo_command)
        status = Collector(operator, k.follower_status)
        for c in (commands, status):
            stack.callback(c.close)
        wait_for(
            lambda: (follower.put(k.follower_status, b"s"), _payloads(status))[1],
            5,
            "the robot's status at the base",
            period=0.05,
        )
        for i in range(TRIES):
            operator.put(k.servo_command, f"denied:{i}".encode())
        follower.put(k.servo_command, b"ok")
        wait_for(lambda: b"ok" in _payloads(commands), 5, "the follower's command")
        fake = mapper.liveliness().declare_token(k.alive("planner"))
        own = mapper.liveliness().declare_token(k.alive("mapper"))
        stack.callback(fake.undeclare)
        stack.callback(own.undeclare)
        wait_for(
            lambda: (
                "mapper"
                in {
                    str(r.ok.key_expr).rsplit("/", 1)[-1]
                    for r in follower.liveliness().get(k.alive_all, timeout=1.0)
                    if r.ok
                }
            ),
            5,
            "alive/mapper on the robot",
        )
        time.sleep(0.2)
        assert [p for p in _payloads(commands) if p.startswith(b"denied")] == []
        alive = [
            str(r.ok.key_expr) for r in follower.liveliness().get(k.alive_all, timeout=1.0) if r.ok
        ]
        assert sorted(alive) == [k.alive("mapper"), k.alive("planner")], alive  # one planner
        assert seen.count("follower") >= 1 and seen.count("planner") == 1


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
    writers_of = {suffix: w | net.relays() for suffix, w in WRITERS.items()}
    for suffix, writers in writers_of.items():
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
    assert net.denied == 2 * TRIES * sum(len(IDENTITIES) - len(w) for w in writers_of.values())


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
    for suffix, rightful in ANSWERERS.items():
        answerers = rightful | net.relays()
        may_ask = ASKERS[suffix] | net.relays()
        key = net.key(suffix)
        seen: list[str] = []
        servers = []
        for ident in sorted(answerers) + sorted(set(IDENTITIES) - answerers):
            servers.append(_answer(net.open(ident), key, ident, seen))
        for s in servers:
            net.stack.callback(s.close)
        askers = {i: net.open(i) for i in IDENTITIES}
        allowed = sorted(may_ask)

        # the route is up: an allowed asker gets the rightful answer (positive control)
        def answered(key: str = key, asker: zenoh.Session = askers[allowed[0]]) -> list[str]:
            return _ask(asker, key, 0.5)

        wait_for(answered, 5, f"an answer on {suffix}", period=0.05)
        for ident in IDENTITIES:
            replies = _ask(askers[ident], key)
            if ident in may_ask:
                assert sorted(replies) == sorted(answerers), (suffix, ident, replies)
            else:
                net.denied += 1
                assert replies == [], (suffix, ident, replies)
        net.denied += len(IDENTITIES) - len(answerers)  # the fake queryables
        assert set(seen) == answerers, (suffix, sorted(set(seen)))
        # every allowed asker's query (and the probe) reached each rightful answerer once
        assert len(seen) == (len(may_ask) + 1) * len(answerers), (suffix, len(seen))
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
            own = {ident} if ident in names else set()
            expected = set(names) if ident in net.relays() else own
            net.denied += len(names) - len(expected)
            if expected:
                wait_for(lambda: expected <= visible(), 5, f"{ident}'s tokens")  # noqa: B023
            else:
                time.sleep(0.3)
            assert visible() == expected, ident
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


def test_no_sim_keys_outside_simulation(creds: Creds) -> None:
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
# the whole simulated stack with each mode on


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.xdist_group("realtime")
@pytest.mark.parametrize("mode", MODES)
@rerun_if_host_froze
def test_simulated_stack_runs_with_security(mode: str, tmp_path: Path) -> None:
    from shared.client import ClientError, client_session, execute, plan
    from shared.codec import decode
    from shared.messages import ErrorReply, ExecuteRequest, FollowerStatus, PlanRequest
    from tests.system_harness import ALL, assert_run_done, stack

    creds = _init(mode, tmp_path / "creds").dir
    sections = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}}
    t0 = time.monotonic()
    with stack(ALL, env=security_env(creds, mode), sections=sections) as st:
        assert st.cfg.security.mode == mode
        assert all(e.startswith("tls/" if mode == "mtls" else "tcp/") for e in st.cfg.zenoh.connect)
        for name in ALL:
            assert st.alive(name), name
        assert f"{mode} as follower" in st.output.text()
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


def test_security_init_takes_the_mode_the_deployment_file_asks_for(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With --config, the file's [security] mode decides (a contradicting --mode is refused,
    nothing written); mtls on a file with tcp/ endpoints says which to change."""
    d = tmp_path / "creds"
    dep = tmp_path / "robot.toml"
    dep.write_text(f'[security]\nmode = "usrpwd"\ncredentials = "{d}"\n', encoding="utf-8")
    assert flipper(["security", "init", str(d), "--config", str(dep), "--mode", "mtls"]) == 2
    assert "says [security] mode = 'usrpwd'" in capsys.readouterr().err and not d.exists()
    assert flipper(["security", "init", str(d), "--config", str(dep)]) == 0
    assert users_file(d).is_file() and not (d / "ca.pem").exists()
    capsys.readouterr()
    plain = tmp_path / "plain.toml"
    plain.write_text('[zenoh]\nconnect = ["tcp/10.0.0.1:7447"]\n', encoding="utf-8")
    assert flipper(["security", "init", str(tmp_path / "pki"), "--config", str(plain)]) == 0
    out = capsys.readouterr().out
    assert 'mode = "mtls"' in out and "warning: mtls needs tls/ endpoints" in out
    assert "tcp/10.0.0.1:7447" in out and (tmp_path / "pki" / "ca.pem").is_file()
