"""Transport toolkit over a real loopback router: discovery (history), errors, shutdown."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from shared import keys
from shared.messages import JointCommand, JointState, now
from shared.transport import (
    REALTIME_TRANSPORT,
    Node,
    NoReply,
    RemoteError,
    RequestRejected,
    ServiceWatcher,
    ZenohSettings,
    build_config,
    discover,
    wait_for_service,
)


@pytest.fixture
def network(zenoh_router):
    return zenoh_router.settings


def test_late_joiner_sees_services_already_there_and_departures(network) -> None:
    with Node(network, "bot", "robot_emulator", "a") as early:
        early.announce()
        with Node(network, "bot", "coordinator") as late:
            watcher = ServiceWatcher(late.session, "robot_emulator")
            try:
                assert [s.instance for s in watcher.wait(1, timeout=5)] == ["a"]
                second = Node(network, "bot-2", "robot_emulator", "b")
                second.announce()
                assert {s.robot for s in watcher.wait(2, timeout=5)} == {"bot", "bot-2"}
                second.close()
                deadline = time.monotonic() + 5
                while len(watcher.present()) != 1 and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert [s.robot for s in watcher.present()] == ["bot"]
            finally:
                watcher.close()
            # A liveliness get right after a token's departure can come back empty on zenoh
            # 1.10 (seen here); a moment later it answers again.
            deadline = time.monotonic() + 5
            while (
                not (found := discover(late.session, "robot_emulator"))
                and time.monotonic() < deadline
            ):
                time.sleep(0.2)
            assert [s.robot for s in found] == ["bot"]


def test_wait_for_service_times_out_clearly(network) -> None:
    with (
        Node(network, "bot", "coordinator") as node,
        pytest.raises(TimeoutError, match="inference"),
    ):
        wait_for_service(node.session, "inference", timeout=0.5)


def test_handler_errors_become_error_replies_and_service_survives(network) -> None:
    calls = []

    def handler(cmd: JointCommand) -> JointState:
        calls.append(cmd.seq)
        if cmd.seq == 2:
            raise RequestRejected("seq 2 is not welcome")
        if cmd.seq == 3:
            raise ZeroDivisionError("bug")
        return JointState(
            seq=cmd.seq,
            stamp=now(),
            tick=0,
            position=cmd.position,
            velocity=cmd.position,
            applied=cmd.position,
        )

    with Node(network, "bot", "robot_emulator", "x") as server, Node(network, "bot", "c") as client:
        server.serve(keys.robot_step("bot"), JointCommand, handler, dims={"J": 7})
        server.announce()
        wait_for_service(client.session, "robot_emulator", timeout=5)
        key = keys.robot_step("bot")
        ok = client.request(key, JointCommand(seq=1, stamp=now(), position=np.ones(7)), JointState)
        assert ok.seq == 1
        with pytest.raises(RemoteError) as rejected:
            client.request(key, JointCommand(seq=2, stamp=now(), position=np.ones(7)), JointState)
        assert rejected.value.code == "bad_request"
        with pytest.raises(RemoteError) as crashed:
            client.request(key, JointCommand(seq=3, stamp=now(), position=np.ones(7)), JointState)
        assert crashed.value.code == "internal" and "ZeroDivisionError" in crashed.value.message
        with pytest.raises(RemoteError) as bad:
            client.request(key, JointCommand(seq=4, stamp=now(), position=np.ones(5)), JointState)
        assert bad.value.code == "decode_error"
        assert (
            client.request(
                key, JointCommand(seq=5, stamp=now(), position=np.ones(7)), JointState
            ).seq
            == 5
        )
        assert calls == [1, 2, 3, 5]  # the malformed one never reached the handler


def test_no_reply_when_nobody_serves(network) -> None:
    with Node(network, "bot", "c") as client, pytest.raises(NoReply, match="no reply"):
        client.request(
            keys.robot_info("bot"),
            JointCommand(seq=1, stamp=0.0, position=np.zeros(7)),
            JointState,
            timeout=0.5,
        )


def test_subscriber_worker_skips_bad_samples(network) -> None:
    got: list[int] = []
    done = threading.Event()

    def on_cmd(cmd: JointCommand, _key: str) -> None:
        got.append(cmd.seq)
        if cmd.seq == 3:
            done.set()

    with Node(network, "bot", "robot_emulator", "s") as server, Node(network, "bot", "c") as client:
        server.subscribe(keys.robot_command("bot"), JointCommand, on_cmd, dims={"J": 7})
        pub = client.publisher(keys.robot_command("bot"))
        time.sleep(0.3)
        from shared.codec import encode

        pub.put(encode(JointCommand(seq=1, stamp=now(), position=np.zeros(7))))
        pub.put(b"garbage")
        pub.put(encode(JointCommand(seq=2, stamp=now(), position=np.zeros(3))))
        pub.put(encode(JointCommand(seq=3, stamp=now(), position=np.zeros(7))))
        assert done.wait(5)
    assert got == [1, 3]


def test_settings_from_env() -> None:
    s = ZenohSettings.from_env(
        {
            "FLEXTRACK_ZENOH_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447",
            "FLEXTRACK_ZENOH_MODE": "peer",
        },
        connect=None,
    )
    assert s.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447") and s.mode == "peer"
    assert ZenohSettings.from_env({}, connect="tcp/127.0.0.1:1").connect == ("tcp/127.0.0.1:1",)
    assert ZenohSettings.from_env({}).as_env()["FLEXTRACK_ZENOH_CONNECT"] == "tcp/127.0.0.1:7447"
    # how long a service waits for its router (containers start in any order)
    assert ZenohSettings.from_env({}).wait == 5.0
    assert ZenohSettings.from_env({"FLEXTRACK_ZENOH_WAIT": "600"}).wait == 600.0
    with pytest.raises(ValueError, match="FLEXTRACK_ZENOH_WAIT='soon' is not seconds"):
        ZenohSettings.from_env({"FLEXTRACK_ZENOH_WAIT": "soon"})


WILDCARDS = ["flextrack/bot/robot/*", "flextrack/bot/robot/**", "flextrack/bot/robot/comm$*",
             "flextrack/*/robot/command", "flextrack/**", "flextrack/bot/**"]  # fmt: skip


def test_endpoints_refuse_wildcard_puts_and_queries(network) -> None:
    """Without any ACL a wildcard put or query reaches the endpoint; the Node refuses it."""
    from shared.codec import encode

    got: list[str] = []
    with Node(network, "bot", "robot_emulator", "w") as server, Node(network, "bot", "c") as client:
        server.subscribe(keys.robot_command("bot"), JointCommand, lambda m, k: got.append(k))
        server.serve(
            keys.robot_step("bot"), JointCommand, lambda m: JointState(1, 0.0, 1, *[m.position] * 3)
        )
        time.sleep(0.3)
        cmd = JointCommand(seq=1, stamp=now(), position=np.zeros(7))
        for key in WILDCARDS:
            client.session.put(key, encode(cmd))
        for key in [w.replace("command", "step").replace("comm$*", "st$*") for w in WILDCARDS]:
            with pytest.raises(RemoteError) as refused:
                client.request(key, cmd, JointState, timeout=2.0)
            assert refused.value.code == "wrong_key"
        client.session.put(keys.robot_command("bot"), encode(cmd))
        deadline = time.monotonic() + 3
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
        assert got == [keys.robot_command("bot")]  # only the put on the exact key


def test_a_flood_on_one_key_never_stalls_the_node(network) -> None:
    """5000 msg/s on a subscription (slow handler) for 1 s: the node's queryable still answers
    within 100 ms, and the handler saw at most the per-key rate limit."""
    from shared.codec import encode

    handled = []

    def slow(_msg: JointCommand, _key: str) -> None:
        handled.append(1)
        time.sleep(0.002)  # 500/s at most: the flood outruns it 10x

    with Node(network, "bot", "robot_emulator", "f") as server, Node(network, "bot", "c") as client:
        server.subscribe(keys.robot_command("bot"), JointCommand, slow, rate_hz=200.0)
        server.serve(
            keys.robot_info("bot"), JointCommand, lambda m: JointState(1, 0.0, 1, *[m.position] * 3)
        )
        time.sleep(0.3)
        payload = encode(JointCommand(seq=1, stamp=now(), position=np.zeros(7)))
        stop = threading.Event()

        def flood() -> None:
            pub = client.session.declare_publisher(keys.robot_command("bot"))
            t0 = time.monotonic()
            for i in range(5000):
                if stop.is_set():
                    break
                pub.put(payload)
                time.sleep(max(0.0, t0 + (i + 1) / 5000 - time.monotonic()))

        flooder = threading.Thread(target=flood)
        flooder.start()
        latencies = []
        cmd = JointCommand(seq=1, stamp=now(), position=np.zeros(7))
        with Node(network, "bot", "observer") as asker:
            while flooder.is_alive():
                t = time.monotonic()
                asker.request(keys.robot_info("bot"), cmd, JointState, timeout=2.0)
                latencies.append(time.monotonic() - t)
                time.sleep(0.02)
        stop.set()
        flooder.join()
    assert latencies and max(latencies) < 0.1, f"info latencies {max(latencies):.3f} s"
    assert len(handled) < 200 * 1.5 + 50  # rate-limited to 200/s (+ the burst), not 5000


def test_a_liveliness_flood_with_a_stuck_callback_never_blocks_the_session(network) -> None:
    """A watcher's on_change that does not return (or a flood of tokens) must not stall the
    receive path of the session it watches on: its queryable still answers while 600 tokens
    come and go, and once the callback returns the watcher ends with exactly the real one."""
    release = threading.Event()

    def stuck(_inst, _present) -> None:
        release.wait(20.0)

    with Node(network, "bot", "robot_emulator", "w") as server, Node(network, "bot", "c") as client:
        server.serve(
            keys.robot_info("bot"), JointCommand, lambda m: JointState(1, 0.0, 1, *[m.position] * 3)
        )
        watcher = server.watch("teleop", on_change=stuck)
        try:
            time.sleep(0.3)
            real = client.session.liveliness().declare_token(keys.alive("bot", "teleop", "real"))
            fake = [
                client.session.liveliness().declare_token(keys.alive("bot", "teleop", f"f{i}"))
                for i in range(600)
            ]
            for token in fake:
                token.undeclare()
            cmd = JointCommand(seq=1, stamp=now(), position=np.zeros(7))
            t = time.monotonic()
            client.request(keys.robot_info("bot"), cmd, JointState, timeout=3.0)
            assert time.monotonic() - t < 1.0  # answered with the callback still stuck
            release.set()
            deadline = time.monotonic() + 10
            while [s.instance for s in watcher.present()] != ["real"]:
                assert time.monotonic() < deadline, f"{len(watcher.present())} present"
                time.sleep(0.05)
            real.undeclare()
        finally:
            release.set()


def test_bench_echo_keys() -> None:
    from shared import keys

    assert keys.bench_echo("baxter", "f1", "ping") == "flextrack/baxter/bench/f1/ping"
    with pytest.raises(ValueError):
        keys.bench_echo("baxter", "f1", "pang")
    with pytest.raises(ValueError):
        keys.bench_echo("baxter", "a/b", "ping")


def test_realtime_transport_tuning_applies_unless_a_config_file_chose_otherwise(tmp_path) -> None:
    queue = "transport/link/tx/queue/size/real_time"
    plain = build_config(ZenohSettings(connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(plain.get_json(queue)) == REALTIME_TRANSPORT[queue] == 16
    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "client" }')
    chosen = tmp_path / "chosen.json5"
    chosen.write_text("{ transport: { link: { tx: { queue: { size: { real_time: 8 } } } } } }")
    for path, want in ((silent, 16), (chosen, 8)):
        config = build_config(ZenohSettings(connect=(), config_file=str(path)))
        assert json.loads(config.get_json(queue)) == want, path.name


def test_oversized_inputs_are_refused_by_size_and_the_node_keeps_serving(network) -> None:
    """A payload over its type's cap: a query gets decode_error at once, a put is dropped
    before it is copied, and the next good input is served (issue 25)."""
    import zenoh

    from shared.codec import max_bytes

    got: list[int] = []
    with Node(network, "bot", "robot_emulator", "z") as server, Node(network, "bot", "c") as client:
        server.subscribe(keys.robot_command("bot"), JointCommand, lambda c, _k: got.append(c.seq),
                         dims={"J": 7})  # fmt: skip
        server.serve(keys.robot_info("bot"), JointCommand, lambda c: c, dims={"J": 7})
        time.sleep(0.3)
        huge = b"\x00" * (max_bytes(JointCommand, {"J": 7}) + 1)
        t0 = time.monotonic()
        replies = list(client.session.get(keys.robot_info("bot"), payload=huge, timeout=5))
        assert time.monotonic() - t0 < 2.0
        assert replies and replies[0].err is not None
        assert b"over its cap" in replies[0].err.payload.to_bytes()
        pub = client.session.declare_publisher(keys.robot_command("bot"))
        pub.put(zenoh.ZBytes(huge))
        pub.put(encode_cmd(7))
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got == [7]
        assert any("cap" in reason for reason in server._dropped)


def encode_cmd(seq: int) -> bytes:
    from shared.codec import encode

    return encode(JointCommand(seq=seq, stamp=now(), position=np.zeros(7)))


def test_zenoh_drops_messages_over_the_largest_legal_size_at_every_process() -> None:
    from shared.transport import MAX_MESSAGE_BYTES

    path = "transport/link/rx/max_message_size"
    for settings in (
        ZenohSettings(),
        ZenohSettings(mode="router", connect=(), listen=("tcp/127.0.0.1:1",)),
    ):
        assert json.loads(build_config(settings).get_json(path)) == MAX_MESSAGE_BYTES < 2**25
