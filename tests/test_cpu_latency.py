"""The CPU wake-up latency request (``[scheduling] cpu_wakeup_latency_us``,
``shared.scheduling.hold_cpu_latency``): what is written, for how long, and the refusals."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from shared.deployment import DeploymentError, load_deployment
from shared.scheduling import (
    CPU_LATENCY_DEVICE,
    CPU_LATENCY_NO_LIMIT_US,
    SchedulingError,
    cpu_latency_now,
    hold_cpu_latency,
)

ON_THE_DEVICE = pytest.mark.skipif(
    os.geteuid() != 0 or not os.path.exists(CPU_LATENCY_DEVICE),
    reason=f"needs root and {CPU_LATENCY_DEVICE} (make test runs as root)",
)


def test_the_request_is_written_as_one_native_32_bit_integer(tmp_path: Path) -> None:
    """What the kernel reads as a binary request (any other length it parses as hex); that
    the request lasts while the file is open is the kernel's, tested on the device below."""
    dev = tmp_path / "latency"
    dev.write_bytes(b"")
    f = hold_cpu_latency(123, device=str(dev), require_device=False)
    try:
        assert not f.closed
        assert dev.read_bytes() == struct.pack("=i", 123)
    finally:
        f.close()


def test_an_ordinary_file_in_the_device_s_place_is_refused(tmp_path: Path) -> None:
    """``echo 0 > /dev/cpu_dma_latency`` in a container's /dev leaves a file that holds
    nothing: the service must not say it holds the latency."""
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"0\n")
    with pytest.raises(SchedulingError, match="not the kernel's character device"):
        hold_cpu_latency(0, device=str(dev))
    assert dev.read_bytes() == b"0\n"  # nothing written to it


def test_out_of_range_latencies_are_refused(tmp_path: Path) -> None:
    for bad in (-1, CPU_LATENCY_NO_LIMIT_US + 1):
        with pytest.raises(ValueError, match="0..2000000000 us"):
            hold_cpu_latency(bad, device=str(tmp_path / "never-opened"))
    assert not (tmp_path / "never-opened").exists()
    cfg = load_deployment(None, overrides={"scheduling.cpu_wakeup_latency_us": 0})
    assert cfg.scheduling.cpu_wakeup_latency_us == 0
    assert load_deployment(None).scheduling.cpu_wakeup_latency_us is None  # off by default
    with pytest.raises(DeploymentError, match="cpu_wakeup_latency_us"):
        load_deployment(None, overrides={"scheduling.cpu_wakeup_latency_us": -5})


def test_a_missing_device_is_refused_by_name(tmp_path: Path) -> None:
    missing = tmp_path / "cpu_dma_latency"
    with pytest.raises(SchedulingError, match="does not exist") as info:
        hold_cpu_latency(0, device=str(missing))
    assert str(missing) in str(info.value) and "cpu_wakeup_latency_us" in str(info.value)
    assert not missing.exists()  # not created in its place


def test_other_errors_are_refusals_too(monkeypatch: pytest.MonkeyPatch) -> None:
    def refused(path: str, flags: int) -> int:
        raise OSError(6, "No such device or address", path)

    monkeypatch.setattr("shared.scheduling._open_device", refused)
    with pytest.raises(SchedulingError, match="opening /dev/cpu_dma_latency: No such device"):
        hold_cpu_latency(0)


@ON_THE_DEVICE
def test_no_write_access_says_how_to_allow_it() -> None:
    """The real refusal of the real device, for a user without the right: a child that has
    imported the code as root becomes nobody (setuid drops root's capabilities), then asks."""
    code = """
import os, pwd
from shared.scheduling import SchedulingError, hold_cpu_latency
nobody = pwd.getpwnam("nobody")
os.setgroups([])
os.setgid(nobody.pw_gid)
os.setuid(nobody.pw_uid)
try:
    hold_cpu_latency(0)
except SchedulingError as exc:
    print(exc)
"""
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert r.returncode == 0, r.stderr
    assert "at 0 us: writing /dev/cpu_dma_latency needs root, or a udev rule" in r.stdout
    assert 'KERNEL=="cpu_dma_latency"' in r.stdout and "docker --device" in r.stdout


def test_a_service_that_cannot_hold_it_refuses_to_start() -> None:
    """Exit 1, saying why, before the session opens (no router is needed to see it)."""
    code = """
import functools, sys
import shared.service
from shared.scheduling import hold_cpu_latency
shared.service.hold_cpu_latency = functools.partial(hold_cpu_latency, device="/nonexistent/dev")
from services.tracker_bridge.main import main
sys.exit(main(["--connect", "tcp/127.0.0.1:9"]))
"""
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={
            **os.environ,
            "PYTHONPATH": os.getcwd(),
            "FLIPPER_SCHEDULING__CPU_WAKEUP_LATENCY_US": "10",
        },
    )
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "cannot hold the CPU wake-up latency at 10 us" in r.stderr
    assert "/nonexistent/dev does not exist" in r.stderr


@ON_THE_DEVICE
def test_the_kernel_holds_the_request_while_the_file_is_open() -> None:
    before = cpu_latency_now()
    want = 37
    f = hold_cpu_latency(want)
    try:
        # the strictest request applies: ours, unless another process holds a stricter one
        assert cpu_latency_now() == min(before, want)
    finally:
        f.close()
    assert cpu_latency_now() == before
