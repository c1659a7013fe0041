"""``flipper demo --replay BAG``: a recorded real run replayed through the system (pose only).

Starts the router, the tracker bridge (``replay`` source) and the follower (which receives
the poses but is not asked to drive), records ``tracker/pose`` and the follower's status for
the bag's duration, and writes ``replay.png`` (the tracked S_middle,2 over the matching
authors' map when the bag is named like one, e.g. ``step_20.bag``) and ``replay.json``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.codec import MessageError, decode
from shared.messages import FollowerStatus, Pose


def run_replay_demo(bag: Path, out: Path, *, duration: float | None = None) -> dict[str, Any]:
    from services.tracker_bridge.replay import load_run
    from shared.client import client_session
    from shared.demo import free_port, local_env
    from shared.launcher import Launcher, LaunchSpec, ServiceSpec
    from shared.maps import shared_data_dir
    from shared.plan_io import write_json_atomic
    from shared.pose import base_from_rigid_body
    from shared.robot import load_robot

    if not bag.is_file():
        raise RuntimeError(f"{bag}: no such bag file")
    recorded = load_run(bag)
    span = recorded.duration if duration is None else duration
    env = local_env(free_port(), tracker_bridge={"source": "replay", "replay_bag": str(bag)})
    spec = LaunchSpec(
        services=[
            ServiceSpec(name="router", command=["flipper-router"]),
            ServiceSpec(name="follower", command=["flipper-follower"]),
            ServiceSpec(name="tracker_bridge", command=["flipper-tracker-bridge"]),
        ]
    )
    out.mkdir(parents=True, exist_ok=True)
    from shared.demo import RunRecorder, ServiceLog

    poses: list[tuple[float, Pose]] = []
    rates: list[float] = []
    launcher = Launcher(spec, None, env=env, out=ServiceLog(), log_dir=out / "logs")
    # record before the bridge starts so the first frames are kept
    with launcher, client_session(launcher.cfg) as session:
        rec = RunRecorder(session, launcher.keys)
        t_end = time.monotonic() + span + 0.5
        while time.monotonic() < t_end:
            time.sleep(0.1)
        rec.close()
        raw = {k: list(v) for k, v in rec.raw.items()}
    for t, data in raw["pose"]:
        try:
            poses.append((t, decode(data, Pose)))
        except MessageError:
            continue
    for _, data in raw["status"]:
        try:
            st = decode(data, FollowerStatus)
        except MessageError:
            continue
        if st.pose_rate > 0:
            rates.append(st.pose_rate)
    robot = load_robot(None)
    valid = [(t, p) for t, p in poses if p.valid]
    if not valid:
        raise RuntimeError("no valid pose was received from the replay")
    pos = np.array([p.position for _, p in valid])
    quat = np.array([p.orientation for _, p in valid])
    origin, yaw, pitch, roll = base_from_rigid_body(pos, quat, robot)
    times = np.array([x[0] for x in poses])
    summary = {
        "bag": str(bag),
        "poses": len(poses),
        "valid_poses": len(valid),
        "recorded_rate_hz": recorded.mean_rate,
        "received_rate_hz": (
            float((len(times) - 1) / (times[-1] - times[0])) if len(times) > 1 else None
        ),
        "follower_pose_rate_hz": rates[-1] if rates else None,
        "final_position": [float(v) for v in origin[-1]],
        "max_abs_lateral": float(np.max(np.abs(origin[:, 1]))),
        "pitch_range_deg": [float(np.degrees(pitch.min())), float(np.degrees(pitch.max()))],
    }
    write_json_atomic(out / "replay.json", summary)
    _figure(out / "replay.png", bag, origin, yaw, pitch, roll, shared_data_dir())
    return summary


def _figure(
    path: Path,
    bag: Path,
    origin: np.ndarray,
    yaw: np.ndarray,
    pitch: np.ndarray,
    roll: np.ndarray,
    data_dir: Path | None,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.maps import load_authors_png

    fig, (top, ang) = plt.subplots(2, 1, figsize=(9, 8))
    png = data_dir / "star-center-maps" / f"{bag.stem}.png" if data_dir is not None else None
    if png is not None and png.is_file():
        emap = load_authors_png(png)
        x0, x1, y0, y1 = emap.extent
        top.imshow(emap.heights, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", alpha=0.6)
    top.plot(origin[:, 0], origin[:, 1], ".", ms=2, label="tracked S_middle,2 (replayed)")
    top.set_xlim(-0.2, 1.0)
    top.set_ylim(-0.4, 0.4)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.legend(loc="upper right")
    top.set_title(f"replay of {bag.name}: the authors' real run, aligned to start at the origin")
    s = origin[:, 0]
    for a, name in ((pitch, "pitch"), (roll, "roll"), (yaw, "yaw")):
        ang.plot(s, np.degrees(a), label=name)
    ang.set_xlabel("x (m)")
    ang.set_ylabel("deg")
    ang.grid(alpha=0.3)
    ang.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
