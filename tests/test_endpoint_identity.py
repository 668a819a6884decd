"""Clients refuse an endpoint that does not prove which arm it drives, or whose replies
contradict it (issue 25, client side): collection, studies and `status`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fakes.lockstep import CollectRobot as FakeRobot
from fakes.lockstep import trajectory_response

from services.coordinator.cli.deploy import service_health
from services.coordinator.clients.robot import (
    RobotClient,
    RobotMismatch,
    endpoint_identity_problem,
)
from services.coordinator.runs.collect import collect
from shared import keys
from shared.messages import InfoRequest, RobotInfo, TrajectoryResponse, now
from shared.robot import ImplausibleEndpoint, lag_contradiction
from shared.robot_description import load_arm
from shared.transport import Node
from tests.test_dataset import _check_complete, _create

ARM = load_arm()


def _info(**changes) -> RobotInfo:
    info = RobotInfo(
        seq=1, stamp=now(), robot_id="r", model=ARM.robot_model, kind="emulator",
        joint_names=list(ARM.joint_names), lower=ARM.lower, upper=ARM.upper,
        velocity_limit=ARM.velocity_limit, fingerprint=ARM.fingerprint(),
    )  # fmt: skip
    if "instance" in {f.name for f in dataclasses.fields(RobotInfo)}:  # the endpoint core's
        changes.setdefault("instance", "a1")
    return dataclasses.replace(info, **changes)


def _client(info: RobotInfo) -> RobotClient:
    client = RobotClient(None, "r")  # type: ignore[arg-type]  # no request: info is cached
    client._info = info
    return client


def test_check_arm_refuses_an_endpoint_without_a_fingerprint() -> None:
    assert _client(_info()).check_arm().fingerprint == ARM.fingerprint()
    with pytest.raises(RobotMismatch, match="carries no fingerprint") as err:
        _client(_info(fingerprint="")).check_arm()
    assert "\n" not in str(err.value) and "'r'" in str(err.value)
    with pytest.raises(RobotMismatch, match="this build expects"):
        _client(_info(fingerprint="0123456789abcdef")).check_arm()
    assert endpoint_identity_problem(_info(joint_names=["a"] * 7), ARM) is not None


def _lagging(q_c: np.ndarray) -> np.ndarray:
    q, x = np.empty_like(q_c), q_c[0].copy()
    for i, u in enumerate(q_c):
        x += 0.3 * (u - x)
        q[i] = x
    return q


def test_a_reply_that_echoes_its_command_contradicts_a_lagging_arm() -> None:
    q_c = ARM.home + np.linspace(0, 0.3, 200)[:, None] * np.ones(7)
    assert lag_contradiction(q_c, _lagging(q_c)) is None
    why = lag_contradiction(q_c, q_c.copy())
    assert why is not None and "199 of 199 moving rows" in why
    still = np.repeat(ARM.home[None], 200, axis=0)  # a robot at rest says nothing
    assert lag_contradiction(still, still) is None


class EchoRobot(FakeRobot):
    """A fake endpoint under a robot id: answers at once with q == q_d."""

    def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
        self.calls.append(command)
        return trajectory_response(command, command)


def test_collection_records_nothing_from_a_fake_endpoint(tmp_path) -> None:
    ds, q_d = _create(tmp_path / "ds")
    fake, real = EchoRobot("fake"), FakeRobot("real")
    report = collect(ds, q_d, [fake, real], progress=False)
    assert report.retired == ["fake"] and len(fake.calls) == 1
    assert report.per_endpoint == {"fake": 0, "real": 12}
    why = report.failures[0].error
    assert why.startswith("ImplausibleEndpoint: fake: measured q equals the setpoint")
    _check_complete(ds, q_d)  # every trajectory once, each from the real robot


def test_status_marks_an_endpoint_without_a_fingerprint_refused(zenoh_router) -> None:
    with Node(zenoh_router.settings, robot="fake", service="robot_emulator", instance="f") as n:
        n.serve(keys.robot_info("fake"), InfoRequest, lambda _r: _info(fingerprint=""))
        n.serve(keys.robot_info("real"), InfoRequest, lambda _r: _info())
        import time

        time.sleep(0.3)
        assert service_health(n.session, "robot_emulator", "fake").startswith("[red]refused")
        assert "carries no fingerprint" in service_health(n.session, "robot_emulator", "fake")
        assert not service_health(n.session, "robot_emulator", "real").startswith("[red]")


def test_a_study_refuses_the_first_reply_of_a_fake_endpoint(zenoh_router) -> None:
    from shared.messages import TrajectoryRequest, TrajectoryResponse

    def echo(req: TrajectoryRequest) -> TrajectoryResponse:
        c = req.command
        return TrajectoryResponse(seq=req.seq, stamp=now(), position=c, velocity=0 * c,
                                  applied=c, flags=np.zeros(len(c), np.int64))  # fmt: skip

    with Node(zenoh_router.settings, robot="fake", service="robot_emulator", instance="f") as n:
        n.serve(keys.robot_info("fake"), InfoRequest, lambda _r: _info())  # a copied info
        n.serve(keys.robot_trajectory("fake"), TrajectoryRequest, echo, dims={"J": 7})
        import time

        time.sleep(0.3)
        robot = RobotClient(n.session, "fake")
        robot.check_arm()  # the copied info passes: its replies give it away
        q_c = ARM.home + np.linspace(0, 0.2, 100)[:, None] * np.ones(7)
        with pytest.raises(ImplausibleEndpoint, match="contradicts its info") as err:
            robot.run_trajectory(q_c, start=q_c[0])
        assert "\n" not in str(err.value)
        robot.close()
