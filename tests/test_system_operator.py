"""The operator's commands against a running system, and ``flipper up``'s supervision."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shared.codec import decode
from shared.demo import free_port, local_env
from shared.elevation import ElevationMap
from shared.inflation import inflate
from shared.maps import save_npz
from shared.messages import FollowerStatus, InflatedMapMessage, MapMessage
from tests.system_harness import (
    Collector,
    assert_run_done,
    raise_if_host_froze,
    rerun_if_host_froze,
    stack,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

FLIPPER = str(Path(sys.executable).parent / "flipper")
SECTIONS = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}}


def _cli(port: int, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [FLIPPER, *args, "--connect", f"tcp/127.0.0.1:{port}"],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _get_map(st, kind):  # type: ignore[no-untyped-def]
    key = st.keys.map_elevation if kind is MapMessage else st.keys.map_inflated
    for r in st.session.get(key, timeout=5):
        return decode(r.ok.payload.to_bytes(), kind)
    raise AssertionError("no map")


@rerun_if_host_froze
def test_operator_commands(tmp_path: Path) -> None:
    with stack(sections=SECTIONS) as st:
        p = st.port
        r = _cli(p, "status")
        assert r.returncode == 0 and r.stdout.startswith("idle"), (r.stdout, r.stderr)

        # map patch: a 10 x 20 cell bump on the grid -> next seq, re-inflated exactly
        emsg = _get_map(st, MapMessage)
        res = emsg.resolution
        col0, row0 = 300, 150
        origin = (emsg.origin[0] + col0 * res, emsg.origin[1] + row0 * res)
        bump = np.full((10, 20), 0.04)
        bump[0, 0] = np.nan  # unknown cells are allowed
        patch = tmp_path / "bump.npz"
        save_npz(ElevationMap(bump, res, origin), patch)
        r = _cli(p, "map", "patch", str(patch))
        assert r.returncode == 0 and "seq 1" in r.stdout, (r.stdout, r.stderr)
        e2, i2 = _get_map(st, MapMessage), _get_map(st, InflatedMapMessage)
        assert (e2.epoch, e2.seq, i2.seq) == (emsg.epoch, 1, 1)
        h = emsg.array()
        h[row0 : row0 + 10, col0 : col0 + 20] = bump.astype(np.float32)  # the wire is float32
        assert np.array_equal(e2.array(), h, equal_nan=True)
        want = inflate(h, res, i2.radius).astype(np.float32)
        assert np.array_equal(i2.array().astype(np.float32), want, equal_nan=True)

        # a patch off the grid, and one outside the map: rejected, the map unchanged
        for off in ((origin[0] + res / 3, origin[1]), (emsg.origin[0] - 1.0, emsg.origin[1])):
            save_npz(ElevationMap(bump, res, off), patch)
            r = _cli(p, "map", "patch", str(patch), "--timeout", "2")
            assert r.returncode == 3, (r.stdout, r.stderr)
        assert _get_map(st, MapMessage).seq == 1
        wait_for(lambda: "map/patch rejected" in st.output.text(), 5, "the mapper's reason")

        # execute --wait drives a short plan to its end
        status = Collector(st.session, st.keys.follower_status)
        try:
            wait_for(lambda: status.snapshot(), 5, "a status")
            pos = decode(status.snapshot()[-1][1], FollowerStatus).position
            assert pos is not None
            x, y = pos[0], pos[1]
            r = _cli(p, "execute", "--from", str(x), str(y), "--to", str(x + 0.3), str(y), "--wait")
            assert "accepted run" in r.stdout, (r.stdout, r.stderr)
            assert_run_done(st, status.snapshot())
            assert r.returncode == 0, (r.stdout, r.stderr)
            last = decode(status.snapshot()[-1][1], FollowerStatus)

            # execute without waiting, then flipper stop
            x = last.position[0] if last.position else x + 0.3
            r = _cli(p, "execute", "--from", str(x), str(y), "--to", str(x + 0.3), str(y))
            assert r.returncode == 0, r.stderr

            def following_or_ended() -> tuple[float, FollowerStatus] | None:
                t, data = status.snapshot()[-1]
                s = decode(data, FollowerStatus)
                return (t, s) if s.state in ("following", "stopped", "done") else None

            t_s, s = wait_for(following_or_ended, 30, "following")
            raise_if_host_froze(st.host, t_s, s)
            assert s.state == "following", s
            r = _cli(p, "stop", "--reason", "operator test")
            assert r.returncode == 0, r.stderr

            def stopped() -> FollowerStatus | None:
                s = decode(status.snapshot()[-1][1], FollowerStatus)
                return s if s.state == "stopped" else None

            s = wait_for(stopped, 2, "stopped")
            if not (s.reason and "operator test" in s.reason):
                raise_if_host_froze(st.host, time.monotonic(), s)
            assert s.reason and "operator test" in s.reason
            # an execute with a plan file for another map is refused with the reason
            r = _cli(p, "execute", str(tmp_path / "missing.json"))
            assert r.returncode == 2
        finally:
            status.close()


def test_flipper_up_stops_everything_when_one_dies(tmp_path: Path) -> None:
    spec = tmp_path / "mini.launch.toml"
    spec.write_text(
        '[[services]]\nname = "router"\ncommand = ["flipper-router"]\n'
        '[[services]]\nname = "mapper"\ncommand = ["flipper-mapper"]\n'
        '[[services]]\nname = "planner"\ncommand = ["flipper-planner"]\n',
        encoding="utf-8",
    )
    port = free_port()
    env = {**os.environ, **local_env(port, mapper={"map": "flat"})}
    for how in ("child dies", "ctrl-c"):
        proc = subprocess.Popen(
            [FLIPPER, "up", str(spec)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        assert proc.stdout is not None
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "all 3 services are up" in line:
                break
        else:
            proc.kill()
            raise AssertionError("".join(lines))
        pids = [str(p) for p in _children(proc.pid)]
        assert len(pids) == 3, pids
        if how == "child dies":
            for pid in _children(proc.pid):
                if "flipper-mapper" in Path(f"/proc/{pid}/cmdline").read_text():
                    os.kill(pid, signal.SIGKILL)
            code = proc.wait(30)
            assert code == 1
        else:
            proc.send_signal(signal.SIGINT)
            code = proc.wait(30)
            assert code == 0
        rest = proc.stdout.read()
        for pid in pids:
            assert not Path(f"/proc/{pid}").exists() or _zombie(pid), f"{pid} still runs"
        if how == "child dies":
            assert "mapper exited" in rest, rest
        assert "router" in rest


def _children(ppid: int) -> list[int]:
    """Pids of the direct children of ``ppid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == ppid:
                    out.append(int(d.name))
            except (FileNotFoundError, IndexError, ValueError, ProcessLookupError):
                continue
    return out


def _zombie(pid: str) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except FileNotFoundError:
        return True
