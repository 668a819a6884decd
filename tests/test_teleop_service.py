"""The teleop service: its adapter on a fake node, then the real process over loopback Zenoh
(scripted session end to end, network twists, bad samples, reset, clean shutdown)."""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fakes.node import FakeNode

from services.teleop.config import TeleopConfig
from services.teleop.controller import run_script
from services.teleop.inputs import ScriptSource
from services.teleop.service import TeleopService
from shared import keys
from shared.codec import decode, encode
from shared.messages import (
    FLAG_STOPPED,
    DesiredSetpoint,
    InfoRequest,
    JointState,
    ResetRequest,
    StopCommand,
    TeleopInfo,
    Twist,
)
from shared.periodic import run_periodic
from shared.robot_description import load_arm
from shared.teleop_script import TwistScript, save_script
from shared.transport import (
    RemoteError,
    RequestRejected,
    open_session,
    request,
    wait_for_service,
)

ARM = load_arm()
REPO = Path(__file__).resolve().parents[1]
STATUSES = {"ok", "deadman_released", "input_lost", "infeasible", "solver_error"}
DT = 0.01


def move_script(duration: float = 3.0) -> TwistScript:
    """Rest 0.5 s, move +x at 0.05 m/s for `duration`, then let go of the deadman."""
    v = np.array([0, 0, 0, 0.05, 0, 0.0])
    t = np.array([0.0, 0.5, 0.5 + duration, 1.0 + duration])
    return TwistScript(t, np.array([np.zeros(6), v, np.zeros(6), np.zeros(6)]),
                       np.array([True, True, False, False]))  # fmt: skip


# --- adapter on a fake node (no Zenoh) -------------------------------------------------------
def test_adapter_declares_then_announces_and_publishes() -> None:
    node = FakeNode()
    service = TeleopService(node, ARM, TeleopConfig(time_limit_s=None))  # type: ignore[arg-type]
    service.declare()
    assert node.announced and [p.key for p in node.publishers] == [
        keys.teleop_desired("fake"), keys.robot_stop("fake"),
    ]  # fmt: skip
    service.tick(0, time.monotonic())
    first = decode(node.publishers[0].sent[-1], DesiredSetpoint, {"J": 7})
    assert first.status == "input_lost" and np.array_equal(first.position, ARM.home)
    node.send(
        keys.teleop_twist("fake"), Twist(seq=1, stamp=0.0, twist=np.array([0, 0, 0, 0.05, 0, 0]))
    )
    service.tick(1, time.monotonic())
    moved = decode(node.publishers[0].sent[-1], DesiredSetpoint, {"J": 7})
    assert moved.status == "ok" and moved.seq == 1 and np.linalg.norm(moved.joint_velocity) > 0
    pose = ARM.home + 0.1
    reply = node.query(keys.teleop_reset("fake"), ResetRequest(seq=1, stamp=0.0, position=pose))
    assert np.array_equal(reply.position, pose) and np.array_equal(service.controller.q_d, pose)
    info = node.query(keys.teleop_info("fake"), InfoRequest())
    assert info.source == "network" and info.parameters["catch_up_ticks"] == 25
    with pytest.raises(RequestRejected, match="joint limits"):
        node.query(
            keys.teleop_reset("fake"), ResetRequest(seq=2, stamp=0.0, position=ARM.upper + 1.0)
        )


def test_adapter_stops_the_robot_when_the_input_stops_and_restarts_at_its_held_pose() -> None:
    """Stop now: the tick the twist stops, a StopCommand(hold) goes to robot/stop (ahead of
    q_d); the robot's held pose (FLAG_STOPPED state) becomes q_d; motion sends a resume."""
    node = FakeNode()
    service = TeleopService(node, ARM, TeleopConfig(time_limit_s=None))  # type: ignore[arg-type]
    service.declare()
    stops = node.publishers[1]
    twist = Twist(seq=1, stamp=0.0, twist=np.array([0, 0, 0, 0.05, 0, 0]))
    t = time.monotonic()
    node.send(keys.teleop_twist("fake"), twist)
    service.tick(0, t)
    assert not decode(stops.sent[-1], StopCommand).hold  # motion: resume (harmless at start)
    node.send(keys.teleop_twist("fake"), replace(twist, deadman=False))  # the key let go
    service.tick(1, t + 0.01)
    sent = decode(stops.sent[-1], StopCommand)
    assert sent.hold and len(stops.sent) == 2
    held = ARM.home + 0.03
    z = np.zeros(7)
    node.send(keys.robot_state("fake"), JointState(
        seq=1, stamp=0.0, tick=5, position=held, velocity=z, applied=held, flags=FLAG_STOPPED,
    ))  # fmt: skip
    service.tick(2, t + 0.02)
    np.testing.assert_array_equal(service.controller.q_d, held)  # restarts where the arm is
    node.send(keys.teleop_twist("fake"), twist)
    service.tick(3, t + 0.03)
    assert not decode(stops.sent[-1], StopCommand).hold
    moved = decode(node.publishers[0].sent[-1], DesiredSetpoint, {"J": 7})
    assert np.max(np.abs(moved.position - held)) < 0.01  # from the held pose on
    assert service.info().parameters["stops"] == 1


def test_a_still_twist_sends_the_hold_as_it_arrives_not_at_the_next_tick() -> None:
    """A key let go between ticks: the hold leaves from the twist's thread at once; the next
    tick adds nothing (no second hold, no resume for q_d it integrated from the older twist)."""
    node = FakeNode()
    service = TeleopService(node, ARM, TeleopConfig(time_limit_s=None))  # type: ignore[arg-type]
    service.declare()
    stops = node.publishers[1]
    twist = Twist(seq=1, stamp=0.0, twist=np.array([0, 0, 0, 0.05, 0, 0]))
    node.send(keys.teleop_twist("fake"), twist)
    t = time.monotonic()
    service.tick(0, t)
    assert len(stops.sent) == 1 and not decode(stops.sent[-1], StopCommand).hold
    node.send(keys.teleop_twist("fake"), replace(twist, seq=2, twist=np.zeros(6)))  # let go
    assert len(stops.sent) == 2 and decode(stops.sent[-1], StopCommand).hold  # before a tick
    node.send(keys.teleop_twist("fake"), replace(twist, seq=3, twist=np.zeros(6)))  # again
    service.tick(1, t + 0.01)
    assert len(stops.sent) == 2 and service.info().parameters["stops"] == 1
    # a tick whose QP still saw the moving twist (it arrived still meanwhile): no resume
    service.stop_gate.tick(True)
    service.stop_gate.input_stopped()
    service._stop_order(True)
    assert len(stops.sent) == 2


def test_adapter_with_script_reports_end() -> None:
    node = FakeNode()
    script = move_script(0.2)
    service = TeleopService(
        node, ARM, TeleopConfig(time_limit_s=None), ScriptSource(script), exit_at_end=True
    )  # type: ignore[arg-type]
    service.declare()
    assert keys.teleop_twist("fake") not in node.subs  # a local source: no subscription
    done = [service.tick(k, 1000.0 + k * DT) for k in range(int(script.duration_s / DT) + 5)]
    first = done.index(True)  # the first tick past the script's last sample
    assert abs(first * DT - script.duration_s) <= 1.5 * DT and all(done[first:])


def test_periodic_loop_is_scheduled_from_t0_and_skips_after_a_stall(caplog) -> None:
    seen: list[tuple[int, float]] = []

    def work(k: int, now_s: float) -> None:
        seen.append((k, now_s))
        if k == 2:
            time.sleep(0.15)  # a stall of 7.5 periods: more than max_catch_up = 5

    with caplog.at_level(logging.WARNING, logger="flextrack.periodic"):
        stats = run_periodic(work, 0.02, lambda: False, duration_s=0.4, name="t")
    assert any(r.message.startswith("periodic loop t: tick 3 started") for r in caplog.records)
    ks = [k for k, _ in seen]
    # 0.4 s of 20 ms periods: ticks 0..19, plus tick 20 when the deadline check lands on
    # the boundary on a loaded host.
    assert ks == sorted(set(ks)) and ks[0] == 0 and ks[-1] <= 20
    assert stats.skipped >= 1 and stats.missed >= stats.skipped + 1  # tick 2 overran too
    assert stats.ticks + stats.skipped <= 21
    t0 = seen[0][1]
    assert all(now >= t0 + k * 0.02 - 1e-3 for k, now in seen), "never early"
    # `k >= 3`: a host hiccup that skips tick 3 then fails the count instead of hanging
    assert run_periodic(lambda k, now: k >= 3, 0.001, lambda: False).ticks == 4


def test_failing_input_device_is_a_lost_stream() -> None:
    class Unplugged:
        def read(self, now_s: float):
            raise OSError("device unplugged")

        def close(self) -> None:
            pass

    node = FakeNode()
    service = TeleopService(node, ARM, TeleopConfig(), Unplugged())  # type: ignore[arg-type]
    service.declare()
    for k in range(3):
        service.tick(k, time.monotonic())
    msgs = [decode(raw, DesiredSetpoint, {"J": 7}) for raw in node.publishers[0].sent]
    assert [m.status for m in msgs] == ["input_lost"] * 3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--gamepad"], "gamepad"),  # no pygame or no pad here: a clear error, exit 2
        (["--script", "/nonexistent/s.json"], "cannot read teleop script"),
        (["--script", __file__], ".json or .csv"),
        (["--rate", "0"], "rate_hz"),
    ],
)
def test_cli_refuses_bad_setups(argv: list[str], message: str, capsys) -> None:
    from services.teleop.__main__ import main

    assert main([*argv, "--connect", "tcp/127.0.0.1:1"]) == 2
    assert message in capsys.readouterr().err


# --- the real process ------------------------------------------------------------------------
ROBOT = "teleoptest"


def start_teleop(endpoint: str, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.teleop", "--robot", ROBOT, "--connect", endpoint,
         "--log-level", "INFO", *extra],
        cwd=REPO, stdout=log.open("w"), stderr=subprocess.STDOUT,
    )  # fmt: skip


def stop(proc: subprocess.Popen, log: Path) -> int:
    if proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"teleop did not exit on SIGTERM:\n{log.read_text()[-2000:]}")


class Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.msgs: list[DesiredSetpoint] = []

    def __call__(self, sample) -> None:  # zenoh callback: decode and append only
        msg = decode(sample.payload.to_bytes(), DesiredSetpoint, {"J": 7})
        with self.lock:
            self.msgs.append(msg)

    def snapshot(self) -> list[DesiredSetpoint]:
        with self.lock:
            return list(self.msgs)


@pytest.fixture
def network(zenoh_router):
    with open_session(zenoh_router.settings) as session:
        yield zenoh_router.endpoint, session


def wait_for(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.integration
def test_scripted_session_end_to_end(network, tmp_path: Path) -> None:
    endpoint, session = network
    script = move_script()
    path = save_script(script, tmp_path / "move.json")
    got = Collector()
    sub = session.declare_subscriber(keys.teleop_desired(ROBOT), got)
    log = tmp_path / "teleop.log"
    proc = start_teleop(endpoint, log, "--script", str(path), "--exit-at-end")
    try:
        assert proc.wait(timeout=60) == 0, log.read_text()[-2000:]
    finally:
        stop(proc, log)
        sub.undeclare()
    msgs = got.snapshot()
    # a loaded machine may skip ticks (seq gaps); the schedule itself must cover the script
    assert len(msgs) > 0.5 * script.duration_s / DT, f"{len(msgs)} setpoints\n{log.read_text()}"
    seqs = np.array([m.seq for m in msgs])
    assert np.all(np.diff(seqs) > 0), "in order"
    # the first ticks may beat the subscription's route through the router, and the loop may
    # skip the last ones on a loaded host: a quarter second at the start, 5 ticks at the end
    assert seqs[0] <= 25 and seqs[-1] >= script.duration_s / DT - 5, "ticks span the script"
    assert np.mean(np.diff(seqs) == 1) > 0.8, "one setpoint per tick"
    stamps = np.array([m.stamp for m in msgs])
    assert 0.007 < np.median(np.diff(stamps)) < 0.013, "published at 100 Hz"
    qs = np.array([m.position for m in msgs])
    assert np.all(np.isfinite(qs)) and np.all(qs >= ARM.lower) and np.all(qs <= ARM.upper)
    assert {m.status for m in msgs} <= STATUSES
    consecutive = np.flatnonzero(np.diff(seqs) == 1) + 1
    for i in consecutive:  # q_d(k) = q_d(k-1) + qdot(k) dt
        assert np.allclose(qs[i] - qs[i - 1], msgs[i].joint_velocity * DT, atol=1e-9)
    # it follows the script: the tool moved +x by about 0.05 m/s * 3 s, nothing else
    p0 = ARM.forward_kinematics(qs[0])[1]
    p1 = ARM.forward_kinematics(qs[-1])[1]
    offline = run_script(script, ARM, TeleopConfig())
    p_ref = ARM.forward_kinematics(offline.q_d[-1])[1]
    d = p1 - p0
    assert d[0] > 0.1 and np.linalg.norm(d[1:]) < 0.1 * d[0], d
    assert np.linalg.norm(p1 - p_ref) < 0.03, "the live run ends where the offline run does"
    assert msgs[-1].status in ("deadman_released", "input_lost")
    assert "dropped" not in log.read_text()


@pytest.mark.integration
def test_network_twists_bad_samples_reset_and_shutdown(network, tmp_path: Path) -> None:
    endpoint, session = network
    log = tmp_path / "teleop.log"
    proc = start_teleop(endpoint, log, "--instance", "net")
    got = Collector()
    sub = session.declare_subscriber(keys.teleop_desired(ROBOT), got)
    pub = session.declare_publisher(keys.teleop_twist(ROBOT))
    try:
        wait_for_service(session, "teleop", ROBOT, timeout=60)
        assert wait_for(lambda: len(got.snapshot()) > 10, 20)
        assert got.snapshot()[-1].status == "input_lost"  # nobody sends twists yet
        # bad samples: garbage bytes, NaN, wrong size; each dropped, the loop goes on
        bad = [b"\x00not msgpack"] + [
            encode(Twist(seq=1, stamp=time.time(), twist=tw))
            for tw in (np.array([np.nan, 0, 0, 0, 0, 0]), np.zeros(5))
        ]
        for payload in bad:  # spaced out: the subscription keeps only the newest sample
            pub.put(payload)
            time.sleep(0.2)
        assert wait_for(lambda: log.read_text().count("dropped bad sample") >= 3, 10), (
            log.read_text()
        )
        n_before = len(got.snapshot())
        for seq in range(60):  # 0.6 s of +y at 100 Hz with the deadman held
            twist = np.array([0, 0, 0, 0, 0.05, 0])
            pub.put(encode(Twist(seq=seq, stamp=time.time(), twist=twist, deadman=True)))
            time.sleep(DT)
        moving = got.snapshot()[n_before:]
        assert sum(m.status == "ok" for m in moving) > 20
        pub.put(encode(Twist(seq=99, stamp=time.time(), twist=np.zeros(6), deadman=False)))
        assert wait_for(lambda: got.snapshot()[-1].status == "deadman_released", 5)
        assert wait_for(lambda: got.snapshot()[-1].status == "input_lost", 5)
        # reset to a pose: the stream restarts there
        pose = ARM.home + 0.05
        reply = request(
            session, keys.teleop_reset(ROBOT), ResetRequest(seq=1, stamp=0.0, position=pose),
            DesiredSetpoint, dims={"J": 7},
        )  # fmt: skip
        assert np.array_equal(reply.position, pose)
        assert wait_for(lambda: np.array_equal(got.snapshot()[-1].position, pose), 5)
        with pytest.raises(RemoteError, match="joint limits"):
            request(
                session, keys.teleop_reset(ROBOT),
                ResetRequest(seq=2, stamp=0.0, position=ARM.lower - 1.0), DesiredSetpoint,
            )  # fmt: skip
        assert proc.poll() is None, "still running after every bad input"
        assert all(np.all(np.isfinite(m.position)) for m in got.snapshot())
        # the loop's own counters, over the network: every tick so far, statuses included
        seen = len(got.snapshot())
        info = request(session, keys.teleop_info(ROBOT), InfoRequest(), TeleopInfo)
        ticks = info.parameters["ticks"]
        # a tick counts once its work is done, and the reply may be 20 ms old (cache_s)
        assert info.source == "network" and ticks >= seen - 3 > 0
        assert info.parameters["status_ok"] > 20 and info.parameters["skipped"] >= 0
        statuses = sum(v for k, v in info.parameters.items() if k.startswith("status_"))
        assert abs(statuses - ticks) <= 1  # the tick running while it answered
    finally:
        sub.undeclare()
        pub.undeclare()
        rc = stop(proc, log)
    assert rc == 0, log.read_text()[-2000:]
    assert "teleop stopped" in log.read_text()


def test_cli_bench_prints_json(capsys) -> None:
    import json

    from services.teleop.__main__ import main

    assert main(["--bench", "--bench-ticks", "10", "--bench-seconds", "0.1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["qp"]["n_ticks"] == 10 and out["qp"]["p50_ms"] <= out["qp"]["p99_ms"]
    assert out["deadline"]["ticks"] + out["deadline"]["skipped"] >= 1


def test_the_teleop_loop_makes_up_a_short_stall_instead_of_leaving_a_gap() -> None:
    """A host stall of 8 ticks: the service's loop runs them all at once (q_d has no gap the
    robot would have to hold through), each integrating one dt, as the stall is shorter than
    catch_up_ticks; a stall longer than that skips ticks."""
    for stall_ticks, gap in ((8, False), (40, True)):
        seqs: list[int] = []

        def stall_once(msg: DesiredSetpoint, n: int = stall_ticks, seqs: list = seqs) -> None:
            seqs.append(msg.seq)
            if msg.seq == 3:
                time.sleep(n * DT)

        node = FakeNode()
        service = TeleopService(node, ARM, TeleopConfig(), on_publish=stall_once)  # type: ignore[arg-type]
        service.declare()
        stats = service.run(duration_s=0.6)
        assert seqs == sorted(seqs) and seqs[0] == 0
        assert (seqs != list(range(len(seqs)))) == gap, seqs
        assert (stats.skipped > 0) == gap
