"""The follower's watch of the services a run depends on across the radio (LinkWatch)."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import zenoh

from services.follower.main import LinkWatch
from shared.deployment import DeploymentError, load_deployment


@dataclass
class _Sample:
    key_expr: str
    kind: zenoh.SampleKind


def test_missing_until_seen_gone_again_when_deleted() -> None:
    w = LinkWatch(("planner", "mapper"))
    assert w.missing() == ["planner", "mapper"]  # nothing seen yet: not reachable
    w.callback(_Sample("robots/alpha/alive/planner", zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    w.callback(_Sample("robots/alpha/alive/mapper", zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    assert w.missing() == []
    w.callback(_Sample("robots/alpha/alive/planner", zenoh.SampleKind.DELETE))  # type: ignore[arg-type]
    assert w.missing() == ["planner"]
    w.callback(_Sample("robots/alpha/alive/sim", zenoh.SampleKind.DELETE))  # type: ignore[arg-type]
    assert w.missing() == ["planner"]  # services it does not watch change nothing


def test_an_empty_watch_never_misses_anything() -> None:
    assert LinkWatch(()).missing() == []


def test_unknown_service_names_are_a_configuration_error() -> None:
    env = {"FLIPPER_FOLLOWER__STOP_ON_LINK_LOSS": '["planer"]'}
    with pytest.raises(DeploymentError, match="planer"):
        load_deployment(None, environ=env)
