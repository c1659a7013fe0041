"""Thin Zenoh clients of the contract: what the operator commands and the tests use.

- :func:`client_session`: a client-mode session to the deployment's router, authenticated
  (``[security] mode``, mtls or usrpwd) as ``operator`` (or ``[security] identity``).
- :func:`plan`: one ``plan`` query -> the plan reply or the error reply (never silence: no
  reply at all becomes a :class:`ClientError`).
- :func:`execute`, :func:`stop`.
"""

from __future__ import annotations

import zenoh

from shared.codec import MessageError, decode, encode
from shared.deployment import OPERATOR, DeploymentConfig
from shared.keys import Keys
from shared.messages import (
    ErrorReply,
    ExecuteReply,
    ExecuteRequest,
    Message,
    PlanReply,
    PlanRequest,
    StopRequest,
)
from shared.service import open_session, zenoh_config

__all__ = ["ClientError", "client_session", "execute", "plan", "query", "stop"]


class ClientError(RuntimeError):
    """No answer, or an answer that is not a message of the contract."""


def client_session(cfg: DeploymentConfig, identity: str | None = None) -> zenoh.Session:
    """A client session; ``identity`` None: ``[security] identity``, else ``operator``.

    Raises :class:`shared.deployment.DeploymentError` when the identity's credentials file
    is missing, RuntimeError when the router is unreachable or refuses the credentials.
    """
    conf = zenoh_config(cfg, mode="client", identity=identity)
    who = identity or cfg.security.identity or OPERATOR
    what = "flipper client" if cfg.security.mode == "none" else f"flipper client ({who})"
    return open_session(conf, what)


def query(
    session: zenoh.Session,
    key: str,
    request: Message,
    ok_type: type[Message],
    timeout: float,
) -> Message:
    """One query; the first reply decoded as ``ok_type`` or :class:`ErrorReply`."""
    replies = session.get(key, payload=encode(request), timeout=timeout)
    for reply in replies:
        try:
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), ok_type)
            assert reply.err is not None
            return decode(reply.err.payload.to_bytes(), ErrorReply)
        except MessageError as exc:
            raise ClientError(
                f"{key}: a reply that is not a {ok_type.SCHEMA} message: {exc}"
            ) from None
    raise ClientError(f"{key}: no reply within {timeout:g} s (is the service up?)")


def plan(
    session: zenoh.Session, keys: Keys, request: PlanRequest, timeout: float = 600.0
) -> PlanReply | ErrorReply:
    r = query(session, keys.plan, request, PlanReply, timeout)
    assert isinstance(r, PlanReply | ErrorReply)
    return r


def execute(
    session: zenoh.Session, keys: Keys, request: ExecuteRequest, timeout: float = 660.0
) -> ExecuteReply | ErrorReply:
    r = query(session, keys.follower_execute, request, ExecuteReply, timeout)
    assert isinstance(r, ExecuteReply | ErrorReply)
    return r


def stop(session: zenoh.Session, keys: Keys, reason: str = "operator") -> None:
    session.put(
        keys.follower_stop,
        encode(StopRequest(reason=reason)),
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
