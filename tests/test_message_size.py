"""[zenoh] max_message_bytes: the largest message a session takes in and the codec decodes."""

from __future__ import annotations

import json

import msgpack
import pytest

from shared import codec
from shared.codec import MessageError, decode_map, set_max_message_bytes
from shared.demo import free_port
from shared.deployment import load_deployment
from shared.service import open_session, zenoh_config
from tests.system_harness import wait_for

MIB = 1024 * 1024


def test_the_codec_refuses_a_payload_over_the_limit_before_unpacking() -> None:
    small = msgpack.packb({"schema": "x", "data": b"\0" * 100})
    big = msgpack.packb({"schema": "x", "data": b"\0" * (2 * MIB)})
    try:
        set_max_message_bytes(MIB)
        assert decode_map(small)["schema"] == "x"
        with pytest.raises(MessageError, match="larger than 1048576"):
            decode_map(big)
    finally:
        set_max_message_bytes(codec.MAX_MESSAGE_BYTES)
    assert decode_map(big)["schema"] == "x"
    with pytest.raises(ValueError):
        set_max_message_bytes(0)


def test_the_limit_is_validated_and_reaches_the_zenoh_configuration() -> None:
    cfg = load_deployment(None, environ={"FLIPPER_ZENOH__MAX_MESSAGE_BYTES": str(4 * MIB)})
    conf = zenoh_config(cfg)
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == 4 * MIB
    with pytest.raises(ValueError, match="max_message_bytes"):
        load_deployment(None, environ={"FLIPPER_ZENOH__MAX_MESSAGE_BYTES": "100"})


def test_a_session_drops_a_message_over_its_limit_and_goes_on() -> None:
    """Publisher and subscriber behind a router, the subscriber's session limited to 1 MiB:
    a 2 MiB put never reaches its callback (nothing is assembled), and small ones after it
    do again (under load the first of them can be lost while the link recovers)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {
        "FLIPPER_ZENOH__CONNECT": json.dumps([ep]),
        "FLIPPER_ZENOH__ROUTER_LISTEN": json.dumps([ep]),
    }
    cfg = load_deployment(None, environ=env)
    small_cfg = load_deployment(None, environ={**env, "FLIPPER_ZENOH__MAX_MESSAGE_BYTES": str(MIB)})
    router = open_session(zenoh_config(cfg, mode="router", listen=[ep], connect=[]), "router")
    try:
        sub_s = open_session(zenoh_config(small_cfg), "subscriber")
        pub_s = open_session(zenoh_config(cfg), "publisher")
        got: list[int] = []
        sub = sub_s.declare_subscriber("t/size", lambda s: got.append(len(s.payload.to_bytes())))
        try:

            def routed() -> bool:
                pub_s.put("t/size", b"ping")  # 4 bytes: the probes, ignored below
                return 4 in got

            # the subscription has reached the router (no fixed sleep: a loaded machine)
            wait_for(routed, 10, "the subscription's route", period=0.05)
            pub_s.put("t/size", b"\0" * (2 * MIB))

            def small_arrived() -> bool:
                # repeated: the receiving link may be reset by the big message and come back
                pub_s.put("t/size", b"small")
                return 5 in got

            wait_for(small_arrived, 20, "a small message after the big one", period=0.05)
            assert set(got) <= {4, 5}, got  # the big one never reached the callback
        finally:
            sub.undeclare()
            pub_s.close()
            sub_s.close()
    finally:
        router.close()
