"""The recorder queues samples in the order they were sent, whatever their keys.

A run's plan goes out as a ``put`` (``CongestionControl.BLOCK``, batched) and its commands on
an express publisher right after; with zenoh-python's default callbacks (one thread per
subscriber) the recorder saw some commands before the plan they follow and filed them with
the previous run (a CI failure of ``test_system_link_cut``). With the default callbacks
this test sees most rounds out of order; ``subscribe_topics`` must see none.
"""

from __future__ import annotations

import queue
import struct

import zenoh

from services.recorder.main import Intake, _Sample, subscribe_topics
from shared.demo import free_port, local_env
from shared.deployment import load_deployment
from shared.service import open_session, zenoh_config
from tests.system_harness import wait_for

ROUNDS = 150
PLAN_BYTES = 20_000  # a plan of some 100 configurations; over the SHM threshold


def test_a_plan_and_the_commands_sent_after_it_are_queued_in_that_order() -> None:
    cfg = load_deployment(None, environ=local_env(free_port()))
    router = open_session(
        zenoh_config(cfg, mode="router", listen=cfg.zenoh.router_listen, connect=[]), "router"
    )
    try:
        rec_s = open_session(zenoh_config(cfg), "recorder")
        pub_s = open_session(zenoh_config(cfg), "follower")
        intake = Intake(10 * ROUNDS)
        subs = subscribe_topics(rec_s, "t", ["follower/plan", "servo/command"], intake)
        # express as the follower's; BLOCK (the follower's drop when congested) so that none
        # is lost on a loaded machine and the wait below can count them all
        commands = pub_s.declare_publisher(
            "t/servo/command", express=True, congestion_control=zenoh.CongestionControl.BLOCK
        )
        try:
            got: list[_Sample] = []

            def drain() -> list[_Sample]:
                while True:
                    try:
                        got.append(intake.queue.get_nowait())
                    except queue.Empty:
                        return got

            def routed() -> bool:  # both subscriptions have reached the router
                pub_s.put("t/follower/plan", b"probe")
                commands.put(b"probe")
                return {s.topic for s in drain() if s.data == b"probe"} == {
                    "follower/plan",
                    "servo/command",
                }

            wait_for(routed, 10, "the recorder's subscriptions", period=0.05)
            got.clear()
            for i in range(ROUNDS):
                pub_s.put(
                    "t/follower/plan",
                    struct.pack("<i", i) + b"p" * PLAN_BYTES,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                for j in range(3):
                    commands.put(struct.pack("<ii", i, j))
            wait_for(
                lambda: sum(s.data != b"probe" for s in drain()) >= 4 * ROUNDS,
                30,
                "every sample",
                period=0.05,
            )
        finally:
            for s in subs:
                s.undeclare()
            pub_s.close()
            rec_s.close()
    finally:
        router.close()
    assert intake.dropped == 0
    got = [s for s in got if s.data != b"probe"]  # late probes
    plans = [struct.unpack("<i", s.data[:4])[0] for s in got if s.topic == "follower/plan"]
    assert plans == list(range(ROUNDS))
    seen = -1
    early = []
    for s in got:
        if s.topic == "follower/plan":
            seen = struct.unpack("<i", s.data[:4])[0]
        elif struct.unpack("<ii", s.data)[0] > seen:
            early.append(struct.unpack("<ii", s.data))
    assert early == [], f"{len(early)} commands queued before their plan: {early[:5]}"
    stamps = [s.mono_ns for s in got]
    assert stamps == sorted(stamps)  # the receive times follow the queue's order
