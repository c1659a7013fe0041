"""Generate ``docs/wire-contract.md`` from the message models (``python -m shared.wire_doc``).

``tests/test_wire_doc.py`` checks that the committed page is what this generates, so the page
cannot drift from the code.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from shared import messages as m
from shared.keys import Keys

DOC = Path(__file__).resolve().parent.parent / "docs" / "wire-contract.md"

KEYS: list[tuple[str, str, str, str]] = [
    # key suffix, message(s), how, who
    ("map/elevation", "MapMessage", "put on change (BLOCK) + queryable (latest)", "mapper"),
    ("map/inflated", "InflatedMapMessage", "put on change (BLOCK) + queryable (latest)", "mapper"),
    ("map/patch", "MapPatch", "put", "operator -> mapper"),
    ("plan", "PlanRequest -> PlanReply or ErrorReply", "queryable", "planner"),
    ("tracker/pose", "Pose", "put, the source's rate (100 Hz in simulation)", "tracker bridge"),
    ("servo/command", "ServoCommand", "put, one per pose while running", "follower"),
    ("servo/state", "ServoState", "put, >= 50 Hz (100 Hz)", "servo driver"),
    ("follower/execute", "ExecuteRequest -> ExecuteReply or ErrorReply", "queryable", "follower"),
    ("follower/stop", "StopRequest", "put (BLOCK)", "operator (or the follower)"),
    ("follower/status", "FollowerStatus", "put on change and at 10 Hz (1 Hz idle)", "follower"),
    (
        "follower/plan",
        "RunPlan",
        "put (BLOCK) once per accepted run, before its status",
        "follower",
    ),
    ("sim/mocap", "Pose", "put, 100 Hz (sim only)", "sim"),
    ("sim/joints/command", "SimJointsCommand", "put (sim only)", "servo driver (sim backend)"),
    ("sim/joints/state", "SimJointsState", "put, 100 Hz (sim only)", "sim"),
    ("sim/clock", "SimClockTick", "put, every world step (sim time only)", "sim"),
    ("alive/<name>", "liveliness token", "declared while up", "every service"),
]


def _type(info: Any) -> str:
    ann = info.annotation
    text = getattr(ann, "__name__", None) or str(ann)
    return text.replace("typing.", "").replace("shared.messages.", "").replace("|", "\\|")


def _model_table(model: type[Any]) -> list[str]:
    lines = ["| field | type | required | meaning |", "|---|---|---|---|"]
    for name, info in model.model_fields.items():
        wire = info.alias or name
        req = "yes" if info.is_required() else "no"
        desc = (info.description or "").replace("|", "\\|")
        if wire == "schema":
            desc = f'always `"{model.SCHEMA}"`'
        lines.append(f"| `{wire}` | `{_type(info)}` | {req} | {desc} |")
    return lines


def generate() -> str:
    k = Keys()
    out = [
        "# The wire contract",
        "",
        "Generated from `shared/messages.py` by `python -m shared.wire_doc`; do not edit by hand.",
        "",
        (m.__doc__ or "").strip(),
        "",
        f"Keys are under the deployment's prefix (default `{k.prefix}`, e.g. `robots/alpha`).",
        "",
        "## Keys",
        "",
        "| key | message | how | who writes / answers |",
        "|---|---|---|---|",
    ]
    for suffix, msg, how, who in KEYS:
        out.append(f"| `<prefix>/{suffix}` | {msg} | {how} | {who} |")
    out += [
        "",
        f"`plan` errors (`ErrorReply.error`): {', '.join(f'`{c}`' for c in m.ERROR_CODES)}.",
        f"`follower/execute` errors: {', '.join(f'`{c}`' for c in m.EXECUTE_ERRORS)}.",
        "",
        "## Messages",
    ]
    for model in m.MESSAGE_TYPES:
        out += ["", f"### {model.__name__} (`{model.SCHEMA}`)", ""]
        out.append(" ".join((model.__doc__ or "").split()))
        out.append("")
        out += _model_table(model)
    out += ["", "### JointReport (inside ServoState.joints)", ""]
    out += _model_table(m.JointReport)
    return "\n".join(out) + "\n"


def main() -> int:
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(generate(), encoding="utf-8")
    sys.stdout.write(f"wrote {DOC}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
