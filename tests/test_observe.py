"""record (MCAP), echo, hz: against a publisher on a loopback router."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from services.coordinator.cli.deploy import commands
from services.coordinator.context import CliContext
from services.coordinator.tools.observe import (
    MESSAGE_TYPES,
    McapRecorder,
    decode_any,
    json_schema,
    rate_stats,
    to_jsonable,
)
from shared import keys
from shared.codec import encode
from shared.messages import DesiredSetpoint, JointState, TrajectoryRequest
from shared.transport import open_session

REPO = Path(__file__).resolve().parents[1]


def _state(i: int) -> JointState:
    q = np.full(7, 0.01 * i)
    return JointState(seq=i, stamp=time.time(), tick=i, position=q, velocity=-q, applied=q)


def test_every_message_type_has_a_schema_matching_its_json():
    assert {"JointState", "JointCommand", "TrajectoryResponse", "Twist"} <= set(MESSAGE_TYPES)
    for name, cls in MESSAGE_TYPES.items():
        schema = json_schema(cls)
        assert schema["title"] == name and schema["type"] == "object"
    sch = json_schema(TrajectoryRequest)["properties"]
    assert sch["command"] == {
        "type": "array",
        "items": {"type": "array", "items": {"type": "number"}},
    }
    assert {"type": "null"} in sch["start"]["anyOf"]
    body = to_jsonable(decode_any(encode(_state(3))))
    assert body["position"] == [0.03] * 7 and body["tick"] == 3
    assert set(body) == set(json_schema(JointState)["properties"])


def test_rate_stats_on_synthetic_arrivals():
    st = rate_stats(np.arange(101) * 0.01)
    assert st["rate_hz"] == pytest.approx(100.0) and st["samples"] == 101
    assert st["gap_max_ms"] == pytest.approx(10.0) and st["gap_std_ms"] == pytest.approx(
        0, abs=1e-9
    )
    assert rate_stats(np.array([1.0]))["rate_hz"] == 0.0


class Publisher:
    """JointState on robot/state and DesiredSetpoint on teleop/desired, plus one bad sample."""

    def __init__(self, session, robot: str = "obs"):
        self.session, self.robot = session, robot
        self.sent = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        state_key, desired_key = keys.robot_state(self.robot), keys.teleop_desired(self.robot)
        while not self.stop.is_set():
            self.sent += 1
            self.session.put(state_key, encode(_state(self.sent)))
            if self.sent == 30:  # late enough for every test's subscriber to be there
                self.session.put(state_key, b"not msgpack at all \xc1")
            if self.sent % 10 == 0:
                q = np.zeros(7)
                msg = DesiredSetpoint(
                    seq=self.sent, stamp=time.time(), position=q, joint_velocity=q
                )
                self.session.put(desired_key, encode(msg))
            time.sleep(0.01)

    def __enter__(self) -> Publisher:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()


@pytest.fixture
def network(zenoh_router):
    with open_session(zenoh_router.settings) as session:
        yield zenoh_router.settings, session


def _read_mcap(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "a finished MCAP file has a summary section"
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert json.loads(schema.data)["title"] == schema.name
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


@pytest.mark.integration
def test_recorder_writes_foxglove_readable_mcap(network, tmp_path):
    settings, session = network
    with open_session(settings) as pub_session, Publisher(pub_session) as pub:
        recorder = McapRecorder(session, tmp_path / "run.mcap")
        time.sleep(0.6)
        while pub.sent < 40:  # past the garbage sample at 30
            time.sleep(0.05)
        recorder.close()
    assert pub.sent > 10
    topics = _read_mcap(tmp_path / "run.mcap")
    states = topics["/flextrack/obs/robot/state"]
    assert len(states) == recorder.counts[("flextrack/obs/robot/state", "JointState")]
    assert recorder.undecodable == 1  # the garbage sample, skipped and counted
    ticks = [s["tick"] for s in states]
    assert ticks == sorted(ticks) and len(ticks) >= 10
    for s in states:
        assert s["position"] == pytest.approx([0.01 * s["tick"]] * 7)
    assert topics["/flextrack/obs/teleop/desired"][0]["status"] == "ok"


@pytest.mark.integration
def test_echo_and_hz_commands(network, tmp_path):
    settings, _session = network
    ctx = CliContext(settings=settings, workdir=tmp_path)
    runner = CliRunner()
    with open_session(settings) as pub_session, Publisher(pub_session):
        res = runner.invoke(
            commands,
            ["echo", "flextrack/obs/robot/state", "--count", "3", "--duration", "10"],
            obj=ctx,
        )
        assert res.exit_code == 0, res.output
        lines = [ln for ln in res.output.splitlines() if ln.startswith("flextrack/")]
        assert len(lines) == 3 and all(" JointState {" in ln for ln in lines)
        body = json.loads(lines[0].split(" JointState ", 1)[1])
        assert len(body["position"]) == 7
        res = runner.invoke(commands, ["hz", "flextrack/obs/**", "--duration", "1.5"], obj=ctx)
        assert res.exit_code == 0, res.output
        assert "flextrack/obs/robot/state:" in res.output and "Hz over" in res.output


@pytest.mark.integration
def test_record_command_finishes_the_file_on_ctrl_c(network, tmp_path):
    settings, _session = network
    out = tmp_path / "ctrl-c.mcap"
    script = (
        "import sys; from services.coordinator.cli.deploy import commands;"
        "from services.coordinator.context import CliContext;"
        "from shared.transport import ZenohSettings;"
        f"ctx = CliContext(settings=ZenohSettings(connect=({settings.connect[0]!r},)));"
        f"commands(['record', '--out', {str(out)!r}], obj=ctx, standalone_mode=False)"
    )
    with open_session(settings) as pub_session, Publisher(pub_session):
        proc = subprocess.Popen(
            [sys.executable, "-c", script],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            for line in proc.stderr:  # the command says when it is subscribed
                if line.startswith("recording "):
                    break
            time.sleep(0.5)
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=20)
        finally:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "JointState" in stdout  # the summary table
    assert len(_read_mcap(out)["/flextrack/obs/robot/state"]) > 0


@pytest.mark.integration
def test_a_sample_mcap_cannot_hold_never_ends_the_recording(network, tmp_path):
    """A stamp of 1e300 (finite, so valid on the wire) overflows MCAP's 64-bit time: that
    sample is counted, and the ones after it are still recorded (issue 25)."""
    from shared.codec import encode
    from shared.messages import InfoRequest

    _settings, session = network
    recorder = McapRecorder(session, tmp_path / "run.mcap", key="flextrack/rec/**")
    time.sleep(0.5)
    pub = session.declare_publisher("flextrack/rec/info")
    pub.put(encode(InfoRequest(seq=1, stamp=1e300)))
    for k in range(2, 6):
        pub.put(encode(InfoRequest(seq=k, stamp=time.time())))
    deadline = time.monotonic() + 5
    while sum(recorder.counts.values()) < 4 and time.monotonic() < deadline:
        time.sleep(0.05)
    recorder.close()
    assert recorder.unwritable == 1
    assert [m["seq"] for m in _read_mcap(tmp_path / "run.mcap")["/flextrack/rec/info"]] == [
        2,
        3,
        4,
        5,
    ]


@pytest.mark.integration
def test_watching_runs_the_recorder_and_an_extra_subscriber_and_stops_both(network, tmp_path):
    """bench realtime --watched: the --record recorder and `flextrack echo flextrack/**`
    (children of their own) are up for the block, and gone after it with the file whole."""
    from services.coordinator.tools.observe import watching

    settings, _session = network
    out = tmp_path / "watched.mcap"
    with open_session(settings) as pub_session, Publisher(pub_session):
        with watching(settings, out, tmp_path):
            kids = subprocess.run(["pgrep", "-P", str(os.getpid()), "-f", "services.coordinator"],
                                  capture_output=True, text=True).stdout.split()  # fmt: skip
            assert len(kids) == 2  # the recorder and the extra subscriber
        after = subprocess.run(["pgrep", "-P", str(os.getpid()), "-f", "services.coordinator"],
                               capture_output=True, text=True).stdout.split()  # fmt: skip
    assert after == []
    assert len(_read_mcap(out)["/flextrack/obs/robot/state"]) > 0
