"""``flipper-recorder``: records every run, while it happens, as an MCAP file.

- Subscribes every data key of the contract (and the ``sim/**`` keys in a simulated
  deployment). The callbacks only stamp each sample (wall clock and monotonic receive time)
  and put it on a bounded queue (``[recorder] queue``); a full queue drops the sample and
  counts it, so the recorder can never hold up a publisher or a control loop.
- The callbacks run on Zenoh's receiving thread (``indirect=False``), so the queue holds the
  samples in the order they came off the link. zenoh-python's default runs each
  subscriber's callbacks on a thread of their own, and then samples of different keys are
  queued in any order: a run's first ``servo/command`` could be queued before its
  ``follower/plan`` and filed with the run before it (``shared.service.subscribe_in_order``).
- A run's file opens on its ``follower/plan`` (``<directory>/<run id>.mcap``) and takes every
  sample until the run's ``follower/status`` says ``done`` or ``stopped``, plus ``tail`` s;
  samples outside any run are counted, not written. A new plan closes an open run's file.
- Written without chunks and flushed every ``flush_period`` s: a killed recorder leaves a
  file readable up to then (``shared.recording.read_recording``). Drops are logged (rate
  limited) and written into the file's ``recorder`` metadata when it is closed.
- ``flipper report RUN.mcap`` rebuilds the run report from a recording.
"""

from __future__ import annotations

import argparse
import logging
import queue
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.codec import MessageError, decode
from shared.deployment import DeploymentConfig, is_simulated
from shared.messages import FollowerStatus, RunPlan
from shared.recording import RunFileWriter, configuration_json
from shared.security import DATA_KEYS, SIM_KEYS
from shared.service import ServiceContext, log_limited, main_of, subscribe_in_order

log = logging.getLogger("flipper.recorder")
_RUN_ID = re.compile(r"[A-Za-z0-9_\-]{1,64}\Z")


@dataclass
class _Sample:
    topic: str
    wall_ns: int
    mono_ns: int
    data: bytes


class Intake:
    """The subscribers' side: stamp and enqueue, never block (drops are counted)."""

    def __init__(self, size: int) -> None:
        self.queue: queue.Queue[_Sample] = queue.Queue(maxsize=size)
        self.received = 0  # since the recorder started (zenoh may call back from several
        self.dropped = 0  # threads: the counts change under _lock)
        self._lock = threading.Lock()

    def callback(self, topic: str) -> Any:
        def cb(sample: Any) -> None:
            item = _Sample(topic, time.time_ns(), time.monotonic_ns(), sample.payload.to_bytes())
            try:
                self.queue.put_nowait(item)
                lost = 0
            except queue.Full:
                lost = 1
            with self._lock:
                self.received += 1
                self.dropped += lost

        return cb


def subscribe_topics(session: Any, prefix: str, topics: list[str], intake: Intake) -> list[Any]:
    """One subscriber per topic (``<prefix>/<topic>``) feeding ``intake`` in the order the
    samples came (``shared.service.subscribe_in_order``)."""
    return [subscribe_in_order(session, f"{prefix}/{t}", intake.callback(t)) for t in topics]


class RunSplitter:
    """Decides which file each sample goes to; owns the open run's writer."""

    def __init__(self, directory: Path, configuration: str, prefix: str, tail: float) -> None:
        self.directory = directory
        self.configuration = configuration
        self.prefix = prefix
        self.tail_ns = int(tail * 1e9)
        self.writer: RunFileWriter | None = None
        self.run_id: str | None = None
        self.ends_at: int | None = None  # monotonic ns after which the file closes
        self.outside = 0  # samples outside any run
        self.files: list[Path] = []

    def take(self, s: _Sample, intake: Intake) -> None:
        self.tick(s.mono_ns, intake)
        if s.topic == "follower/plan":
            self._open(s, intake)
        if self.writer is None:
            self.outside += 1
            return
        self.writer.add(s.topic, s.wall_ns, s.mono_ns, s.data)
        if s.topic == "follower/status" and self.ends_at is None:
            try:
                st = decode(s.data, FollowerStatus)
            except MessageError as exc:  # recorded as it came; it cannot end the run
                log_limited(log, "status", logging.WARNING, "follower/status unreadable: %s", exc)
                return
            if st.run_id == self.run_id and st.state in ("done", "stopped"):
                self.ends_at = s.mono_ns + self.tail_ns
                log.info(
                    "run %s %s; recording %.1f s more", self.run_id, st.state, self.tail_ns * 1e-9
                )

    def _open(self, s: _Sample, intake: Intake) -> None:
        try:
            rp = decode(s.data, RunPlan)
        except MessageError as exc:
            log_limited(log, "plan", logging.WARNING, "follower/plan ignored: %s", exc)
            return
        if not _RUN_ID.match(rp.run_id):
            log_limited(log, "plan", logging.WARNING, "follower/plan: bad run id %r", rp.run_id)
            return
        if self.writer is not None:
            log.warning("run %s: a new run began before it ended; closing its file", self.run_id)
            self.close(intake)
        path = self.directory / f"{rp.run_id}.mcap"
        run = {"run_id": rp.run_id, "prefix": self.prefix, "start_wall_ns": str(s.wall_ns)}
        self.writer = RunFileWriter(path, run, self.configuration)
        self.run_id, self.ends_at = rp.run_id, None
        self.files.append(path)
        log.info("recording run %s to %s", rp.run_id, path)

    def tick(self, now_ns: int, intake: Intake) -> None:
        """Close a finished run's file once its tail has passed, even with no new sample."""
        if self.writer is not None and self.ends_at is not None and now_ns > self.ends_at:
            self.close(intake)

    def close(self, intake: Intake) -> None:
        if self.writer is None:
            return
        stats = {  # this file's samples; the recorder's counts since it started
            "written": self.writer.written,
            "received_since_start": intake.received,
            "dropped_since_start": intake.dropped,
        }
        self.writer.close(stats)
        log.info(
            "run %s recorded: %s (%d samples)", self.run_id, self.writer.path, self.writer.written
        )
        self.writer, self.run_id, self.ends_at = None, None, None


def _body(ctx: ServiceContext) -> None:
    rc = ctx.cfg.recorder
    directory = Path(rc.directory)
    directory.mkdir(parents=True, exist_ok=True)
    intake = Intake(rc.queue)
    splitter = RunSplitter(directory, configuration_json(ctx.cfg), ctx.keys.prefix, rc.tail)
    topics = list(DATA_KEYS) + (list(SIM_KEYS) if is_simulated(ctx.cfg) else [])
    subs = subscribe_topics(ctx.session, ctx.keys.prefix, topics, intake)
    ctx.log.info("recording runs into %s (%d keys)", directory.resolve(), len(topics))
    ctx.ready()
    flush_ns = int(rc.flush_period * 1e9)
    last_flush = time.monotonic_ns()
    dropped_seen = 0
    try:
        while not ctx.stop.is_set():
            try:
                s = intake.queue.get(timeout=0.1)
            except queue.Empty:
                s = None
            now = time.monotonic_ns()
            if s is not None:
                splitter.take(s, intake)  # closes a finished run by the sample's own time
            else:
                # nothing queued: a finished run's tail may have passed with no sample (a
                # backlog, by now's time, would have closed it on samples still to come)
                splitter.tick(now, intake)
            if now - last_flush >= flush_ns:
                if splitter.writer is not None:
                    splitter.writer.flush()
                last_flush = now
                if intake.dropped != dropped_seen:
                    log_limited(
                        ctx.log,
                        "drops",
                        logging.WARNING,
                        "%d samples dropped so far (queue of %d full)",
                        intake.dropped,
                        rc.queue,
                    )
                    dropped_seen = intake.dropped
    finally:
        for sub in subs:
            sub.undeclare()
        while True:  # what is queued still goes into the open file
            try:
                splitter.take(intake.queue.get_nowait(), intake)
            except queue.Empty:
                break
        splitter.close(intake)


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--directory", help="where the recordings go ([recorder] directory)")


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {"recorder.directory": args.directory}


def _check(cfg: DeploymentConfig) -> None:
    d = Path(cfg.recorder.directory)
    if d.exists() and not d.is_dir():
        raise ValueError(f"[recorder] directory {d} exists and is not a directory")


main = main_of(
    "recorder",
    "Records every run as an MCAP file (one per run).",
    _body,
    _args,
    _over,
    _check,
)


if __name__ == "__main__":
    raise SystemExit(main(None))
