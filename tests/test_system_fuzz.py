"""Bad input on every key (issue 6, "Bad input, everywhere"): property-based (hypothesis).

One running stack in the simulated world; every key some service subscribes to and every
queryable is fed payloads drawn by hypothesis: random bytes, arbitrary msgpack values, a
real message of that key with one field replaced by an arbitrary value (wrong types, NaN,
infinities, huge numbers, nested junk) or removed, truncated real messages, and heights
whose shape does not match their bytes (up to a claimed 10^5 x 10^5 grid). Afterwards:

- no service died or logged a traceback, and every one is still seen by liveliness;
- the closed loop's streams still flow (poses at ~100 Hz, servo state, follower status);
- every query got exactly one reply: a valid answer, or an error reply with a contract
  error code (``internal`` never);
- logging stayed rate limited: the warning lines during the flood are far fewer than the
  bad messages sent.

The counts tried per key are printed (``-s``) for the README and the issue's note.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from shared.codec import decode, decode_map, encode
from shared.messages import (
    ERROR_CODES,
    EXECUTE_ERRORS,
    ErrorReply,
    ExecuteRequest,
    MapPatch,
    PlanRequest,
    ServoCommand,
    ServoState,
    StopRequest,
)
from tests.system_harness import ALL, Collector, Stack, stack, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

EXAMPLES_PER_KEY = 120
SECTIONS = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}}
TRIED: Counter[str] = Counter()
REPLIES: Counter[str] = Counter()

_scalars = (
    hs.none()
    | hs.booleans()
    | hs.integers(min_value=-(2**63), max_value=2**64 - 1)
    | hs.floats(allow_nan=True, allow_infinity=True)
    | hs.text(max_size=20)
    | hs.binary(max_size=64)
)
_values = hs.recursive(
    _scalars,
    lambda inner: (
        hs.lists(inner, max_size=6) | hs.dictionaries(hs.text(max_size=8), inner, max_size=6)
    ),
    max_leaves=20,
)


def _packed(value: Any) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


@pytest.fixture(scope="module")
def live() -> Iterator[tuple[Stack, dict[str, bytes]]]:
    """The stack and one real, valid message per subscribed key (captured or built)."""
    with stack(sections=SECTIONS) as st:
        k = st.keys
        captured: dict[str, bytes] = {}
        for key in (k.map_inflated, k.tracker_pose, k.servo_state, k.sim_mocap, k.sim_joints_state):
            col = Collector(st.session, key)
            try:
                if key == k.map_inflated:
                    replies = list(st.session.get(key, timeout=5.0))
                    captured[key] = replies[0].ok.payload.to_bytes()
                else:
                    wait_for(lambda c=col: c.snapshot(), 10, f"a message on {key}")
                    captured[key] = col.snapshot()[-1][1]
            finally:
                col.close()
        state = decode(captured[k.servo_state], ServoState)
        captured[k.servo_command] = encode(
            ServoCommand(
                track_left=0.0,
                track_right=0.0,
                alpha_l=state.alpha_l,
                alpha_r=state.alpha_r,
                beta_l=state.beta_l,
                beta_r=state.beta_r,
            )
        )
        sim_cmd = Collector(st.session, k.sim_joints_command)
        try:
            wait_for(lambda: sim_cmd.snapshot(), 10, "a joint command to the simulated motors")
            captured[k.sim_joints_command] = sim_cmd.snapshot()[-1][1]
        finally:
            sim_cmd.close()
        m = decode_map(captured[k.map_inflated])
        captured[k.map_patch] = encode(
            MapPatch(heights=m["heights"][:8], shape=(1, 2), origin=tuple(m["origin"]))
        )
        captured[k.follower_stop] = encode(StopRequest(reason="fuzz"))
        captured[k.plan] = encode(PlanRequest(start=(0.0, 0.0), goal=(1.0, 0.0)))
        captured[k.follower_execute] = encode(
            ExecuteRequest(request=PlanRequest(start=(0.0, 0.0), goal=(1.0, 0.0)))
        )
        yield st, captured


def _payloads(real: bytes) -> hs.SearchStrategy[bytes]:
    """Bad (and sometimes, by chance, good) payloads derived from a real message."""
    fields = sorted(decode_map(real))

    def mutate(field: str, value: Any, drop: bool) -> bytes:
        data = decode_map(real)
        if drop:
            data.pop(field, None)
        else:
            data[field] = value
        return _packed(data)

    def mismatched(rows: int, cols: int, n: int) -> bytes:
        data = decode_map(real)
        data["shape"] = [rows, cols]
        data["heights"] = bytes(4 * n)
        return _packed(data)

    out = (
        hs.binary(max_size=512)
        | _values.map(_packed)
        | hs.builds(mutate, hs.sampled_from(fields), _values, hs.booleans())
        | hs.integers(min_value=0, max_value=max(0, len(real) - 1)).map(lambda n: real[:n])
    )
    if "shape" in fields:
        out = out | hs.builds(
            mismatched,
            hs.integers(min_value=-5, max_value=100_000),
            hs.integers(min_value=-5, max_value=100_000),
            hs.integers(min_value=0, max_value=64),
        )
    return out


SUBSCRIBED = [
    "map/patch",
    "map/inflated",
    "tracker/pose",
    "servo/state",
    "follower/stop",
    "servo/command",
    "sim/joints/command",
    "sim/joints/state",
    "sim/mocap",
]
QUERYABLE = ["plan", "follower/execute"]
FUZZ = settings(
    max_examples=EXAMPLES_PER_KEY,
    deadline=None,
    derandomize=True,  # the same examples in every CI run
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.mark.parametrize("suffix", SUBSCRIBED)
def test_bad_puts_on_every_subscribed_key(
    live: tuple[Stack, dict[str, bytes]], suffix: str
) -> None:
    st, real = live
    key = f"{st.keys.prefix}/{suffix}"

    @FUZZ
    @given(payload=_payloads(real[key]))
    def feed(payload: bytes) -> None:
        st.session.put(key, payload)
        TRIED[suffix] += 1
        time.sleep(0.002)  # a flood, but one the 100 Hz loops share the cores with

    feed()
    _assert_all_well(st)


@pytest.mark.parametrize("suffix", QUERYABLE)
def test_bad_queries_get_one_contract_reply(
    live: tuple[Stack, dict[str, bytes]], suffix: str
) -> None:
    st, real = live
    key = f"{st.keys.prefix}/{suffix}"
    codes = set(ERROR_CODES) | set(EXECUTE_ERRORS)

    @settings(FUZZ, max_examples=EXAMPLES_PER_KEY // 2)
    @given(payload=_payloads(real[key]))
    def ask(payload: bytes) -> None:
        replies = list(st.session.get(key, payload=payload, timeout=60.0))
        assert len(replies) == 1, f"{len(replies)} replies to {payload[:40]!r}"
        TRIED[suffix] += 1
        reply = replies[0]
        if reply.ok is not None:
            REPLIES[f"{suffix}: ok"] += 1
            return
        err = decode(reply.err.payload.to_bytes(), ErrorReply)
        assert err.error in codes and err.error != "internal", err
        REPLIES[f"{suffix}: {err.error}"] += 1

    ask()
    # a query may have started a run (a valid request, by chance): stop it
    st.session.put(st.keys.follower_stop, encode(StopRequest(reason="fuzz done")))
    _assert_all_well(st)


def test_the_flood_was_logged_rate_limited(live: tuple[Stack, dict[str, bytes]]) -> None:
    """Runs last in this module: what the services logged while every key was flooded."""
    st, _ = live
    sent = sum(TRIED.values())
    assert sent >= len(SUBSCRIBED) * EXAMPLES_PER_KEY * 0.9, TRIED
    stamps = [
        m.group(1)
        for line in st.output.text().splitlines()
        if (m := re.search(r"(\d\d:\d\d:\d\d)\.\d{3} \S+ (?:WARNING|ERROR) ", line))
    ]
    per_second = Counter(stamps)
    print(f"bad inputs tried per key: {dict(TRIED)}; replies: {dict(REPLIES)}")
    busiest = max(per_second.values(), default=0)
    print(f"warning lines: {len(stamps)} for {sent} bad inputs; busiest second {busiest}")
    # one line per limiter key per second and service: a few dozen keys at most
    assert busiest <= 40, per_second.most_common(3)
    assert len(stamps) < sent / 4


def _assert_all_well(st: Stack) -> None:
    assert st.launcher.dead() == [], st.launcher.dead()
    assert "Traceback" not in st.output.text()
    for name in ALL:
        assert st.alive(name), name
    k = st.keys
    # all three streams at once over 2.5 s: the idle follower's status comes at 1 Hz
    window = 2.5
    rates = {k.tracker_pose: 100.0, k.servo_state: 50.0, k.follower_status: 1.0}
    cols = {key: Collector(st.session, key) for key in rates}
    try:
        t0 = time.monotonic()
        time.sleep(window)
        counts = {key: len(c.snapshot()) for key, c in cols.items()}
        elapsed = time.monotonic() - t0
    finally:
        for c in cols.values():
            c.close()
    for key, rate in rates.items():
        assert counts[key] >= 0.5 * rate * elapsed, f"{key}: {counts[key]} in {elapsed:.1f} s"
