"""Run recordings as MCAP files (issue 6, "Nothing lost"): writing, reading, and the run log.

A recording holds, per message, its key (the MCAP channel's topic, without the deployment's
prefix), the recorder's receive time (``log_time``, wall clock ns; ``publish_time`` is the
recorder's monotonic clock in ns, which orders and spaces the samples as the follower's own
staleness checks do) and the msgpack payload as it came off the wire (message encoding
``msgpack``, no schema: the payload's own ``schema`` field names its type). Metadata
records: ``run`` (run id, prefix, start), ``configuration`` (the deployment, JSON) and, when
the file is closed properly, ``recorder`` (samples received, written and dropped).

Files are written without chunks and flushed every ``flush_period`` s, so a recorder killed
mid-run leaves a file that :func:`read_recording` reads up to the last flush (it says the
file was truncated). Readers: any MCAP tool (Foxglove, ``mcap cat``) or this module.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from shared.codec import MessageError, decode
from shared.messages import FollowerStatus, Pose, RunPlan, ServoCommand, ServoState

__all__ = [
    "Recording",
    "RecordingError",
    "RunFileWriter",
    "read_recording",
    "run_log_from_samples",
]

ENCODING = "msgpack"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first 8 bytes of every MCAP file
# the RunLog's streams: key suffix -> name in RunLog
RUN_STREAMS = {
    "tracker/pose": "pose",
    "servo/command": "command",
    "servo/state": "state",
    "follower/status": "status",
}


class RecordingError(ValueError):
    """A file that is not a readable run recording; the message says why."""


class RunFileWriter:
    """One run's MCAP file, written as samples arrive (not thread-safe: one writer thread)."""

    def __init__(self, path: Path, run: Mapping[str, str], configuration: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 (closed by close())
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="", library="flipper-recorder")
        self._writer.add_metadata("run", dict(run))
        self._writer.add_metadata("configuration", {"deployment": configuration})
        self._channels: dict[str, int] = {}
        self.written = 0
        self._file.flush()

    def add(self, topic: str, wall_ns: int, mono_ns: int, data: bytes) -> None:
        """One sample: its key suffix, receive times (wall clock and monotonic, ns), payload."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._writer.register_channel(topic, ENCODING, 0)
            self._channels[topic] = ch
        self._writer.add_message(
            ch, log_time=wall_ns, data=data, publish_time=mono_ns, sequence=self.written
        )
        self.written += 1

    def flush(self) -> None:
        self._file.flush()

    def close(self, stats: Mapping[str, int]) -> None:
        """Finish the file (summary and footer) with the recorder's counts."""
        self._writer.add_metadata("recorder", {k: str(v) for k, v in stats.items()})
        self._writer.finish()
        self._file.close()


@dataclass
class Recording:
    """What a recording holds: samples per key suffix as (monotonic receive time in s,
    payload), the metadata records, and whether the file ended early (killed recorder)."""

    samples: dict[str, list[tuple[float, bytes]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False

    def plan(self) -> RunPlan:
        items = self.samples.get("follower/plan", [])
        if not items:
            raise RecordingError("the recording holds no follower/plan message")
        try:
            return decode(items[0][1], RunPlan)
        except MessageError as exc:
            raise RecordingError(f"its follower/plan message is not valid: {exc}") from None

    @property
    def t0(self) -> float:
        """The run's start: the receive time of its plan (s, monotonic)."""
        items = self.samples.get("follower/plan", [])
        if items:
            return items[0][0]
        return min((v[0][0] for v in self.samples.values() if v), default=0.0)


def read_recording(path: Path | str) -> Recording:
    """Every message and metadata record of an MCAP run recording, up to a truncation."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise RecordingError(f"{p}: cannot read: {exc.strerror or exc}") from None
    rec = Recording()
    topics: dict[int, str] = {}
    try:
        for r in StreamReader(io.BytesIO(data), skip_magic=False).records:
            if isinstance(r, Channel):
                topics[r.id] = r.topic
            elif isinstance(r, Message):
                topic = topics.get(r.channel_id)
                if topic is None:
                    raise RecordingError(f"{p}: a message on unknown channel {r.channel_id}")
                rec.samples.setdefault(topic, []).append((r.publish_time * 1e-9, r.data))
            elif isinstance(r, Metadata):
                rec.metadata[r.name] = dict(r.metadata)
    except (struct.error, EOFError, McapError, ValueError) as exc:
        if isinstance(exc, RecordingError):
            raise
        if not rec.metadata and not rec.samples:
            if not data.startswith(MCAP_MAGIC):
                raise RecordingError(
                    f"{p}: not an MCAP recording (it does not start with MCAP's magic bytes)"
                ) from None
            raise RecordingError(f"{p}: not an MCAP recording: {exc}") from None
        rec.truncated = True
    if "run" not in rec.metadata:
        raise RecordingError(f"{p}: not a flipper run recording (no 'run' metadata)")
    return rec


def run_log_from_samples(
    samples: Mapping[str, list[tuple[float, bytes]]], t0: float, run_id: str | None = None
) -> Any:
    """The run's streams as a ``shared.run_report.RunLog``, times in s since ``t0``; samples
    that are not valid messages are skipped (as the follower skips them). With ``run_id``,
    only that run's statuses (a file opens on its plan, which can come just before the
    previous run's last status)."""
    from shared.run_report import RunLog

    def dec(key: str, kind: Any) -> list[tuple[float, Any]]:
        out = []
        for t, data in samples.get(key, []):
            try:
                out.append((t - t0, decode(data, kind)))
            except MessageError:
                continue
        return out

    poses = dec("tracker/pose", Pose)
    cmds = dec("servo/command", ServoCommand)
    states = dec("servo/state", ServoState)
    stats = dec("follower/status", FollowerStatus)
    if run_id is not None:
        stats = [(t, m) for t, m in stats if m.run_id == run_id]
    return RunLog(
        pose_t=np.array([t for t, _ in poses], dtype=np.float64),
        pose_position=np.array([m.position for _, m in poses]).reshape(-1, 3),
        pose_quaternion=np.array([m.orientation for _, m in poses]).reshape(-1, 4),
        pose_valid=np.array([m.valid for _, m in poses], dtype=bool),
        command_t=np.array([t for t, _ in cmds], dtype=np.float64),
        command_track_left=np.array([m.track_left for _, m in cmds], dtype=np.float64),
        command_track_right=np.array([m.track_right for _, m in cmds], dtype=np.float64),
        command_flippers=np.array([m.flippers() for _, m in cmds]).reshape(-1, 4),
        state_t=np.array([t for t, _ in states], dtype=np.float64),
        state_track_left=np.array([m.track_left for _, m in states], dtype=np.float64),
        state_track_right=np.array([m.track_right for _, m in states], dtype=np.float64),
        state_flippers=np.array([m.flippers() for _, m in states]).reshape(-1, 4),
        status_t=np.array([t for t, _ in stats], dtype=np.float64),
        status_state=tuple(m.state for _, m in stats),
        status_target_index=np.array([m.target_index for _, m in stats], dtype=np.int64),
        status_progress=np.array([m.progress for _, m in stats], dtype=np.float64),
        status_reason=tuple(m.reason for _, m in stats),
    )


def configuration_json(cfg: Any) -> str:
    """The deployment as JSON, for the recording's ``configuration`` metadata."""
    return json.dumps(cfg.model_dump(mode="json"), sort_keys=True)
