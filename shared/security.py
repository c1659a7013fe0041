"""Authentication and access control of the Zenoh network (the ``[security]`` section).

Two modes, both with the routers' access-control policy (:func:`access_control`):

- **mutual TLS** (``mode = "mtls"``, the default of ``flipper security init DIR``): a small
  CA made for the deployment and one certificate per identity (:data:`IDENTITIES`: the
  router, each service, and ``operator`` for the operator's commands and tools; see
  ``shared.certificates``). Every endpoint is ``tls/``; each session presents its identity's
  certificate and checks the router's (``verify_name_on_connect``: the router's certificate
  must name the address connected to), the router checks the session's against the CA
  (``enable_mtls``), and the policy's subjects are the certificates' common names;
- **user/password** (``mode = "usrpwd"``, ``flipper security init DIR --mode usrpwd``): one
  random password per identity (``DIR/<identity>.password``, 0600) and the router's
  dictionary ``DIR/users.txt``; the policy's subjects are the usernames.

In both, each service authenticates as its own name, the operator sessions
(``shared.client.client_session``: the ``flipper`` commands, the launcher, the demo) as
``operator`` (``[security] identity`` overrides it); the router refuses at open a session
without valid credentials (client mode fails fast, ``zenoh.ZError``) and enforces
``default_permission: "deny"`` with rules that allow exactly what each service does on the
keys of the contract (:func:`policy_table`; ``python -m shared.security`` prints it as a
table). A denied message raises nothing at its sender: it is dropped at the router, so the
receiver never sees it.

Why mutual TLS is the default of ``init`` (a deployment's ``[security] mode`` itself stays
``"none"``, an open network for the all-in-one simulation on loopback, until it is set):

- the links are encrypted: under usrpwd anyone on the network path (the radio) can read, and
  tamper with, every message of an authenticated session;
- both ends are authenticated: under usrpwd the router checks the client but the client
  does not check the router. Measured here: two routers linked with usrpwd see each other's
  identity only on the listening side; the connecting router's access control finds no
  subject for the link and denies everything on it. So ``router_connect`` (the two-host
  deployment, two routers) is refused under usrpwd, and works under mtls, where both ends
  present a certificate (``router`` relays the contract's messages between the routers,
  since each router has judged its own sessions: whoever holds the router's key can be a
  router, so that key is guarded like the CA's).

usrpwd stays for what it is simpler at: no certificate lifetimes to manage (mtls
certificates expire, default 825 days; ``init --force`` issues new ones), one file per host.

The policy (``prefix`` ``P``, every key below is ``P/<key>``; see :func:`policy_table`):

- everyone authenticated (every identity with a policy) *reads*: subscribes to every data
  key of the contract, queries ``plan``, ``map/elevation`` and ``map/inflated``, and reads
  liveliness (``alive/*``: subscriber and get);
- only the follower puts ``servo/command`` and ``follower/status``, only the servo driver
  ``servo/state``, only the tracker bridge ``tracker/pose``, only the mapper publishes and
  answers ``map/elevation`` and ``map/inflated``, only the planner answers ``plan``, only
  the follower answers ``follower/execute``;
- only the operator puts ``map/patch``, queries ``follower/execute``, and puts
  ``follower/stop`` (the follower may stop itself);
- each service declares only its own liveliness token ``alive/<name>``; the operator none;
- the ``router`` identity reads only: the router's own session is in-process (no link, so
  no check); its password is for router-to-router links, refused under usrpwd (above);
- the ``sim/**`` keys (and the ``sim`` identity) exist only in a simulated deployment
  (:func:`is_simulated`): the sim puts ``sim/mocap`` and ``sim/joints/state``, the servo
  driver ``sim/joints/command``;
- nothing else: no ``delete``, no key outside the contract, no admin space.

How each grant maps onto zenoh's ACL (checked on zenoh 1.10.2): a put needs ``put`` ingress
on the publisher's link and ``put`` egress on the subscriber's; a declared publisher also
needs ``declare_subscriber`` egress (the router tells it who subscribes: without it the
publisher sees no match and sends nothing); a subscriber ``declare_subscriber`` ingress; a
query needs ``query`` ingress and ``reply`` egress on the querier's link, ``query`` egress and
``reply`` ingress on the queryable's (``reply_err`` is a ``reply`` too), which also needs
``declare_queryable`` ingress; a token ``liveliness_token`` ingress; reading liveliness
``declare_liveliness_subscriber``/``liveliness_query`` ingress and ``liveliness_token``
egress. Key expressions match by inclusion: a rule for ``P/servo/command`` does not allow a
subscriber on ``P/servo/**``, so every entity here uses the exact keys.
"""

from __future__ import annotations

import argparse
import json
import secrets
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.certificates import (
    DEFAULT_DAYS,
    DEFAULT_ROUTER_HOSTS,
    CertificateError,
    check_identity,
    check_private,
    init_certificates,
    prepare_directory,
    write_new_file,
)
from shared.deployment import (
    IDENTITIES,
    OPERATOR,
    DeploymentError,
    is_simulated,
    load_deployment,
)
from shared.keys import Keys
from shared.toml_file import read_toml

if TYPE_CHECKING:
    from shared.deployment import DeploymentConfig

__all__ = [
    "IDENTITIES",
    "OPERATOR",
    "Grant",
    "SERVICE_USE",
    "access_control",
    "add_security_command",
    "deployment_lines",
    "init_credentials",
    "is_simulated",
    "password_file",
    "policy_table",
    "read_password",
    "security_env",
    "security_settings",
    "users_file",
]

# Zenoh 1.10's ACL message kinds (its config rejects any other name).
MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)

# key suffixes of the contract (shared.keys, docs/wire-contract.md)
DATA_KEYS = (
    "map/elevation",
    "map/inflated",
    "map/patch",
    "tracker/pose",
    "servo/command",
    "servo/state",
    "follower/stop",
    "follower/status",
    "follower/plan",
)
SIM_KEYS = ("sim/mocap", "sim/joints/command", "sim/joints/state", "sim/clock")
# ``[time] source = "sim"``: every service but the router runs its timers on the world's
# clock (shared.service.run_service subscribes it)
CLOCK = ("sim/clock",)
READ_QUERY_KEYS = ("plan", "map/elevation", "map/inflated")
EXECUTE_KEYS = ("follower/execute",)


@dataclass(frozen=True)
class Use:
    """What one identity's code does on the wire (key suffixes), read from its main.py."""

    puts: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    answers: tuple[str, ...] = ()
    token: bool = True
    reads_liveliness: bool = False
    sim_puts: tuple[str, ...] = ()
    sim_subscribes: tuple[str, ...] = ()


# What every identity does, from services/*/main.py (and backends.py), shared/client.py,
# shared/operator_cli.py, shared/launcher.py and shared/demo.py. The policy is derived from
# it: the puts, answers, queries beyond the read keys (the operator's follower/execute) and
# the token are the identity's own; subscribing, querying the read keys and reading
# liveliness are everyone's (``any authenticated identity may read state and query
# plans``), so those entries only have to stay within them (tests check it).
SERVICE_USE: dict[str, Use] = {
    # its own session is in-process (no link, no ACL check); the name is for router links
    "router": Use(),
    "mapper": Use(
        puts=("map/elevation", "map/inflated"),
        answers=("map/elevation", "map/inflated"),
        subscribes=("map/patch",),
        sim_subscribes=CLOCK,
    ),
    "planner": Use(
        answers=("plan",),
        subscribes=("map/inflated",),
        queries=("map/inflated",),
        sim_subscribes=CLOCK,
    ),
    "tracker_bridge": Use(puts=("tracker/pose",), sim_subscribes=("sim/mocap", *CLOCK)),
    "follower": Use(
        # follower/stop: the follower may stop itself (the contract); it does not today
        puts=("servo/command", "follower/status", "follower/stop", "follower/plan"),
        subscribes=("tracker/pose", "servo/state", "follower/stop", "map/inflated"),
        queries=("plan", "map/elevation"),
        answers=("follower/execute",),
        reads_liveliness=True,  # stop_on_link_loss
        sim_subscribes=CLOCK,
    ),
    "servo_driver": Use(
        puts=("servo/state",),
        subscribes=("servo/command",),
        sim_puts=("sim/joints/command",),
        sim_subscribes=("sim/joints/state", *CLOCK),
    ),
    "sim": Use(
        sim_puts=("sim/mocap", "sim/joints/state", "sim/clock"),
        sim_subscribes=("sim/joints/command",),
    ),
    # every data key of the contract, and the sim's where they exist
    "recorder": Use(subscribes=DATA_KEYS, sim_subscribes=SIM_KEYS),
    # flipper execute/stop/status/map patch, the launcher (liveliness), flipper demo's
    # recorder (tracker/pose, servo/command, servo/state, follower/status)
    OPERATOR: Use(
        puts=("map/patch", "follower/stop"),
        subscribes=(
            "follower/status",
            "map/elevation",
            "tracker/pose",
            "servo/command",
            "servo/state",
        ),
        queries=("plan", "map/elevation", "follower/execute"),
        token=False,
        reads_liveliness=True,
    ),
}
SIM_ONLY_IDENTITIES = ("sim",)


@dataclass(frozen=True)
class Grant:
    """Some messages allowed on some keys in some directions: one ACL rule."""

    id: str
    messages: tuple[str, ...]
    flows: tuple[str, ...]
    keys: tuple[str, ...]

    def rule(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "messages": list(self.messages),
            "flows": list(self.flows),
            "permission": "allow",
            "key_exprs": list(self.keys),
        }


@dataclass
class _Grants:
    grants: list[Grant] = field(default_factory=list)

    def add(self, gid: str, messages: Sequence[str], flow: str, keys: Iterable[str]) -> None:
        ks = tuple(dict.fromkeys(keys))
        if ks:
            self.grants.append(Grant(gid, tuple(messages), (flow,), ks))


def _identities(simulated: bool) -> tuple[str, ...]:
    return tuple(i for i in IDENTITIES if simulated or i not in SIM_ONLY_IDENTITIES)


def policy_table(
    prefix: str, simulated: bool, *, router_links: bool = False
) -> dict[str, list[Grant]]:
    """Every identity's grants (full key expressions). ``"*"``: the grants of everyone.

    Identities without a policy (the ``sim`` outside simulation) are not in the table, and
    so denied everything by the default. ``router_links`` (mutual TLS, where a router link
    is authenticated both ways): the ``router`` identity also relays every message of the
    contract in both directions, since each router has already judged its own sessions.
    """
    k = Keys(prefix)

    def full(suffixes: Iterable[str]) -> list[str]:
        return [f"{k.prefix}/{s}" for s in suffixes]

    data = full(DATA_KEYS + (SIM_KEYS if simulated else ()))
    alive = [k.alive_all]
    read = _Grants()
    read.add("read:subscribe", ["declare_subscriber"], "ingress", data)
    read.add("read:samples", ["put"], "egress", data)
    read.add("read:query", ["query"], "ingress", full(READ_QUERY_KEYS))
    read.add("read:replies", ["reply"], "egress", full(READ_QUERY_KEYS))
    read.add("read:queryables", ["declare_queryable"], "egress", full(READ_QUERY_KEYS))
    read.add(
        "read:liveliness",
        ["declare_liveliness_subscriber", "liveliness_query"],
        "ingress",
        alive,
    )
    read.add("read:tokens", ["liveliness_token"], "egress", alive)
    table: dict[str, list[Grant]] = {"*": read.grants}
    for ident in _identities(simulated):
        use = SERVICE_USE[ident]
        g = _Grants()
        puts = full(use.puts + (use.sim_puts if simulated else ()))
        g.add(f"{ident}:put", ["put"], "ingress", puts)
        g.add(f"{ident}:put-matching", ["declare_subscriber"], "egress", puts)
        answers = full(use.answers)
        g.add(f"{ident}:answer-declare", ["declare_queryable"], "ingress", answers)
        g.add(f"{ident}:answer-queries", ["query"], "egress", answers)
        g.add(f"{ident}:answer-reply", ["reply"], "ingress", answers)
        # queries beyond the read keys are the identity's own (the operator's execute)
        asks = full(q for q in use.queries if q not in READ_QUERY_KEYS)
        g.add(f"{ident}:ask", ["query"], "ingress", asks)
        g.add(f"{ident}:ask-replies", ["reply"], "egress", asks)
        g.add(f"{ident}:ask-matching", ["declare_queryable"], "egress", asks)
        if use.token:
            g.add(f"{ident}:token", ["liveliness_token"], "ingress", [k.alive(ident)])
        if ident == "router" and router_links:
            relay = [m for m in MESSAGES if m != "delete"]
            every = data + full(READ_QUERY_KEYS + EXECUTE_KEYS) + alive
            for flow in ("ingress", "egress"):
                g.add(f"router:relay-{flow}", relay, flow, every)
        table[ident] = g.grants
    return table


def access_control(prefix: str, simulated: bool, mode: str = "usrpwd") -> dict[str, Any]:
    """The router's ``access_control`` configuration (zenoh 1.x JSON), default deny; each
    identity is a subject by its username (``usrpwd``) or certificate common name
    (``mtls``)."""
    if mode not in ("usrpwd", "mtls"):
        raise ValueError(f"no access control for security mode {mode!r}")
    table = policy_table(prefix, simulated, router_links=mode == "mtls")
    everyone = [i for i in table if i != "*"]
    rules = [g.rule() for grants in table.values() for g in grants]
    by = "usernames" if mode == "usrpwd" else "cert_common_names"
    subjects = [{"id": i, by: [i]} for i in everyone]
    policies = [{"rules": [g.id for g in table["*"]], "subjects": everyone}]
    # zenoh refuses a policy with an empty rule list
    policies += [{"rules": [g.id for g in table[i]], "subjects": [i]} for i in everyone if table[i]]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ---------------------------------------------------------------------------------------------
# credentials


def password_file(credentials: str | Path, identity: str) -> Path:
    return Path(credentials) / f"{identity}.password"


def users_file(credentials: str | Path) -> Path:
    return Path(credentials) / "users.txt"


def _private_file(path: Path, what: str) -> Path:
    try:
        return check_private(path, what)
    except CertificateError as exc:
        raise DeploymentError(f"security: {exc}") from None


def read_password(credentials: str | Path, identity: str) -> str:
    """The password of ``identity``; :class:`DeploymentError` naming a missing file."""
    path = _private_file(password_file(credentials, identity), f"the password of {identity!r}")
    try:
        pw = path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise DeploymentError(f"security: cannot read {path}: {exc}") from None
    if not pw:
        raise DeploymentError(f"security: {path} is empty")
    return pw


def security_settings(cfg: DeploymentConfig, identity: str, *, router: bool) -> dict[str, Any]:
    """The zenoh configuration entries (``/`` paths -> values) of ``[security]`` for a session
    of ``identity`` (a router also gets the access-control policy and, under usrpwd, its
    dictionary). Empty for ``mode = "none"``. :class:`DeploymentError` for a credentials
    file that is missing or cannot be used (mtls: see :func:`check_identity`)."""
    sec = cfg.security
    if sec.mode == "none":
        return {}
    if identity not in IDENTITIES:
        raise DeploymentError(f"security: unknown identity {identity!r}")
    assert sec.credentials is not None  # validated with the deployment
    out: dict[str, Any] = {}
    if router:
        out["access_control"] = access_control(cfg.zenoh.prefix, is_simulated(cfg), sec.mode)
    if sec.mode == "mtls":
        try:
            files = check_identity(sec.credentials, identity)
        except CertificateError as exc:
            raise DeploymentError(f"security: {exc}") from None
        tls = "transport/link/tls"
        out[f"{tls}/root_ca_certificate"] = str(files.ca)
        out[f"{tls}/enable_mtls"] = True
        out[f"{tls}/verify_name_on_connect"] = True
        out[f"{tls}/connect_certificate"] = str(files.certificate)
        out[f"{tls}/connect_private_key"] = str(files.key)
        if router:
            out[f"{tls}/listen_certificate"] = str(files.certificate)
            out[f"{tls}/listen_private_key"] = str(files.key)
        return out
    if router:
        users = _private_file(users_file(sec.credentials), "the router's user dictionary")
        out["transport/auth/usrpwd/dictionary_file"] = str(users.resolve())
    out["transport/auth/usrpwd/user"] = identity
    out["transport/auth/usrpwd/password"] = read_password(sec.credentials, identity)
    return out


def _write_private(path: Path, text: str) -> None:
    write_new_file(path, text.encode("utf-8"), 0o600)


def init_credentials(
    directory: str | Path, identities: Sequence[str] = IDENTITIES, *, force: bool = False
) -> list[Path]:
    """Make ``directory`` (0700) with a random password per identity and ``users.txt``.

    Existing credentials are never overwritten unless ``force``. Returns the files written.
    """
    d = Path(directory)
    files = [password_file(d, i) for i in identities] + [users_file(d)]
    prepare_directory(d, files, force=force)
    passwords = {i: secrets.token_urlsafe(24) for i in identities}  # no ':' in it
    for ident, pw in passwords.items():
        _write_private(password_file(d, ident), pw + "\n")
    _write_private(users_file(d), "".join(f"{i}:{pw}\n" for i, pw in passwords.items()))
    return files


def deployment_lines(directory: str | Path, mode: str = "usrpwd") -> str:
    """The ``[security]`` section to add to a deployment file for ``directory``."""
    return (
        f'[security]\nmode = "{mode}"\ncredentials = {json.dumps(str(Path(directory).resolve()))}\n'
    )


def security_env(directory: str | Path, mode: str = "usrpwd") -> dict[str, str]:
    """The environment (``FLIPPER_SECURITY__*``) that turns ``mode`` on with ``directory``."""
    return {
        "FLIPPER_SECURITY__MODE": mode,
        "FLIPPER_SECURITY__CREDENTIALS": str(Path(directory).resolve()),
    }


# ---------------------------------------------------------------------------------------------
# flipper security init


def _cmd_init(args: argparse.Namespace) -> int:
    prog = "flipper security init"
    cfg = None
    mode = args.mode
    try:
        if args.config is not None:
            # the file may already name DIR (not made yet): check everything but that
            cfg = load_deployment(args.config, overrides={"security.mode": "none"}, environ={})
            # the mode the file asks for decides, and a --mode that contradicts it is an error
            raw = read_toml(Path(args.config), "the deployment file", DeploymentError)
            declared = raw.get("security", {}).get("mode")
            if declared in ("mtls", "usrpwd"):
                if mode is not None and mode != declared:
                    raise DeploymentError(
                        f"--mode {mode}, but {args.config} says [security] mode = {declared!r}"
                    )
                mode = declared
    except DeploymentError as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2
    mode = mode or "mtls"
    try:
        if mode == "mtls":
            files = init_certificates(
                args.dir,
                IDENTITIES,
                router_hosts=args.router_host or DEFAULT_ROUTER_HOSTS,
                days=args.days,
                force=args.force,
            )
        else:
            files = init_credentials(args.dir, force=args.force)
    except (FileExistsError, OSError, ValueError) as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2
    d = Path(args.dir).resolve()
    out = sys.stdout
    out.write(f"{prog}: wrote {len(files)} files in {d} (keys and passwords mode 0600):\n")
    for f in files:
        out.write(f"  {f.name}\n")
    target = f"the deployment file {args.config}" if args.config else "the deployment file"
    out.write(f"\nAdd to {target} (or set FLIPPER_SECURITY__MODE / __CREDENTIALS):\n\n")
    out.write(deployment_lines(d, mode))
    if cfg is not None:
        sim = is_simulated(cfg)
        out.write(
            f"\nPolicy for prefix {cfg.zenoh.prefix!r}, "
            f"{'simulated (sim/** keys allowed)' if sim else 'not simulated (no sim/** keys)'}"
            ".\n"
        )
        z = cfg.zenoh
        plain = [e for e in (*z.connect, *z.router_listen, *z.router_connect) if e[:4] != "tls/"]
        if mode == "mtls" and plain:
            out.write(
                f"warning: mtls needs tls/ endpoints; change {', '.join(plain)} in {args.config}\n"
            )
        if cfg.zenoh.router_connect and mode == "usrpwd":
            out.write(
                "warning: this deployment links routers (router_connect): usrpwd cannot "
                "authenticate a router link both ways; use --mode mtls, or connect every "
                "service to one router\n"
            )
    if mode == "mtls":
        hosts = ", ".join(args.router_host or DEFAULT_ROUTER_HOSTS)
        out.write(
            f"\nThe router's certificate names {hosts}: every tls/ endpoint that connects to "
            "a router must use one of these (--router-host adds more). Each host needs "
            "ca.pem and its own identities' .pem and .key (keep the .key files 0600); keep "
            f"ca.key off the robot. Certificates expire in {args.days} days.\n"
        )
    else:
        out.write(
            "\nEach host needs its own identity's file (the router: users.txt and "
            "router.password; the operator's machine: operator.password); keep them 0600.\n"
        )
    return 0


def add_security_command(sub: Any) -> None:
    """Add ``security init`` to the ``flipper`` sub-command parser."""
    p = sub.add_parser("security", help="credentials of the Zenoh network (mtls or usrpwd)")
    ssub = p.add_subparsers(dest="security_command", metavar="SECCOMMAND", required=True)
    q = ssub.add_parser(
        "init",
        help="make a credentials directory: a CA and one certificate per identity (mtls), "
        "or one password per identity and the router's users.txt (usrpwd)",
    )
    q.add_argument("dir", metavar="DIR", help="the credentials directory (created, 0700)")
    q.add_argument(
        "--mode",
        choices=("mtls", "usrpwd"),
        default=None,
        help="mtls (the default, unless --config's [security] mode says otherwise: encrypted "
        "links, both ends authenticated, router links allowed) or usrpwd",
    )
    q.add_argument(
        "--router-host",
        action="append",
        metavar="HOST",
        help="mtls: an address or DNS name the routers are reached by (repeatable; "
        f"default {' and '.join(DEFAULT_ROUTER_HOSTS)})",
    )
    q.add_argument(
        "--days", type=int, default=DEFAULT_DAYS, help="mtls: certificate lifetime in days"
    )
    q.add_argument("--config", metavar="FILE", help="the deployment it is for (checked)")
    q.add_argument("--force", action="store_true", help="replace existing credentials")
    q.set_defaults(func=_cmd_init)


def policy_markdown(prefix: str = "flipper", simulated: bool = True) -> str:
    """The policy as a markdown table (identity, messages, flow, keys)."""
    lines = ["| identity | messages | flow | keys |", "|---|---|---|---|"]
    for ident, grants in policy_table(prefix, simulated).items():
        who = "everyone" if ident == "*" else ident
        for g in grants:
            keys = ", ".join(f"`{x}`" for x in g.keys)
            lines.append(f"| {who} | {', '.join(g.messages)} | {g.flows[0]} | {keys} |")
    return "\n".join(lines) + "\n"


def _main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover - a doc helper
    p = argparse.ArgumentParser(description="print the access-control policy")
    p.add_argument("--prefix", default="flipper")
    p.add_argument("--not-simulated", action="store_true")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.json:
        sys.stdout.write(json.dumps(access_control(a.prefix, not a.not_simulated), indent=2))
    else:
        sys.stdout.write(policy_markdown(a.prefix, not a.not_simulated))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())
