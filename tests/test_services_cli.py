"""Every service is its own console script: --help works, bad configuration is a clear error
(exit 2) before any session opens; the deployment file, environment and options merge in
that order; the compose files name only commands that exist."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from shared.deployment import DeploymentError, load_deployment
from shared.launcher import DEFAULT_SPEC, load_spec
from shared.service import RateLimiter

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
SCRIPTS = [
    "flipper-router",
    "flipper-mapper",
    "flipper-planner",
    "flipper-tracker-bridge",
    "flipper-follower",
    "flipper-servo-driver",
    "flipper-sim",
]


def _run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    import os

    return subprocess.run(
        [str(BIN / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **(env or {})},
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_help(script: str) -> None:
    r = _run(script, "--help")
    assert r.returncode == 0, r.stderr
    assert "--config" in r.stdout and "--prefix" in r.stdout and "--connect" in r.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_config_file_is_a_clear_error(script: str, tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[follower]\nforward_speed = -1\n[zenoh]\nprefix = 'a//b'\n", encoding="utf-8")
    r = _run(script, "--config", str(cfg))
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "bad configuration" in r.stderr and "forward_speed" in r.stderr
    assert "Traceback" not in r.stderr


def test_service_specific_bad_values(tmp_path: Path) -> None:
    r = _run("flipper-mapper", "--map", "nosuchscenario")
    assert r.returncode == 2 and "mapper.map" in r.stderr, r.stderr
    r = _run("flipper-servo-driver", "--backend", "dynamixel", "--port", str(tmp_path / "nodev"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "nodev" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    r = _run("flipper-tracker-bridge", "--source", "replay")
    assert r.returncode == 2 and "replay_bag" in r.stderr, r.stderr
    r = _run("flipper-tracker-bridge", "--source", "replay", "--bag", str(tmp_path / "no.bag"))
    assert r.returncode == 2, r.stderr


def test_unreachable_router_fails_fast() -> None:
    from shared.demo import free_port

    r = _run("flipper-planner", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 1 and "cannot open the zenoh session" in r.stderr, r.stderr


def test_layers_file_env_options(tmp_path: Path) -> None:
    f = tmp_path / "d.toml"
    f.write_text('[zenoh]\nprefix = "robots/alpha"\n[follower]\nforward_speed = 0.04\n')
    cfg = load_deployment(f, environ={})
    assert cfg.zenoh.prefix == "robots/alpha" and cfg.follower.forward_speed == 0.04
    cfg = load_deployment(f, environ={"FLIPPER_FOLLOWER__FORWARD_SPEED": "0.03"})
    assert cfg.follower.forward_speed == 0.03
    cfg = load_deployment(
        f,
        environ={"FLIPPER_FOLLOWER__FORWARD_SPEED": "0.03"},
        overrides={"follower.forward_speed": 0.02},
    )
    assert cfg.follower.forward_speed == 0.02
    with pytest.raises(DeploymentError, match="nosuch"):
        load_deployment(f, environ={"FLIPPER_FOLLOWER__NOSUCH": "1"})
    with pytest.raises(DeploymentError, match="no such|not found|cannot"):
        load_deployment(tmp_path / "missing.toml", environ={})
    # FLIPPER_CONFIG names the file when no path is given
    cfg = load_deployment(None, environ={"FLIPPER_CONFIG": str(f)})
    assert cfg.zenoh.prefix == "robots/alpha"


def test_rate_limiter_one_line_per_key_per_second() -> None:
    now = [0.0]
    rl = RateLimiter(1.0, clock=lambda: now[0])
    assert rl.allow("a") == (True, 0)
    for _ in range(50):
        now[0] += 0.01
        assert rl.allow("a")[0] is False
    assert rl.allow("b") == (True, 0)
    now[0] = 1.0
    assert rl.allow("a") == (True, 50)


def test_compose_files_name_real_commands() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    scripts = set(pyproject["project"]["scripts"])
    dc = yaml.safe_load((ROOT / "compose" / "docker-compose.yml").read_text(encoding="utf-8"))
    names = set(dc["services"])
    assert names == {
        "router",
        "sim",
        "mapper",
        "planner",
        "tracker_bridge",
        "servo_driver",
        "follower",
        "recorder",
    }
    for name, svc in dc["services"].items():
        cmd = svc["command"]
        assert cmd[0] in scripts, f"{name}: {cmd[0]} is not a console script of the project"
    assert dc["services"]["router"]["build"]["dockerfile"] == "compose/Dockerfile"
    docker = (ROOT / "compose" / "Dockerfile").read_text(encoding="utf-8")
    assert "pip install" in docker
    # the deployment file the images use is valid
    load_deployment(ROOT / "compose" / "hosts.toml", environ={})
    # the two-host deployment: each side's launch spec and deployment file
    for side in ("robot", "base"):
        spec, cfg = load_spec(ROOT / "compose" / f"{side}.launch.toml")
        assert [s.name for s in spec.services][0] == "router"
        assert all(s.command[0] in scripts for s in spec.services)
        assert cfg is not None
        dep = load_deployment(cfg, environ={})
        assert dep.zenoh.mode == "client"
    robot = load_deployment(ROOT / "compose" / "robot.toml", environ={})
    assert robot.follower.stop_on_link_loss == ("planner",)
    assert load_deployment(ROOT / "compose" / "base.toml", environ={}).zenoh.router_connect
    spec, cfg = load_spec(DEFAULT_SPEC)
    assert [s.name for s in spec.services][0] == "router"
    assert all(s.command[0] in scripts for s in spec.services)
    assert cfg is not None
    load_deployment(cfg, environ={})
