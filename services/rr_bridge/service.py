"""Wiring of a `Bridge` to flextrack's robot keys on a Zenoh `Node` (no argument parsing)."""

from __future__ import annotations

import logging
import time

import numpy as np

from services.rr_bridge.arm import ArmIdentity
from services.rr_bridge.bridge import Bridge, Motion, MotionFailed
from services.rr_bridge.config import BridgeConfig
from shared import keys
from shared.command_lease import COMMANDER_SERVICE, NotCommander
from shared.feedforward_mode import FeedforwardRejected, LinearFilter
from shared.messages import (
    FeedforwardCommand,
    FeedforwardFilter,
    InfoRequest,
    JointCommand,
    JointState,
    ResetRequest,
    RobotInfo,
    TrajectoryRequest,
    TrajectoryResponse,
    now,
)
from shared.robot_description import ArmDescription
from shared.safety import CommandRejected
from shared.transport import Node, RequestRejected

log = logging.getLogger("flextrack.rr_bridge")


def robot_info(config: BridgeConfig, identity: ArmIdentity) -> RobotInfo:
    """The arm the robot's own report matched (`identity.match_arm`): its names, limits and
    fingerprint; the robot's report and the bridge settings as parameters."""
    desc = identity.desc
    return RobotInfo(
        seq=0, stamp=now(), robot_id=config.robot_id, model=desc.robot_model,
        kind="bridge", joint_names=list(desc.joint_names), lower=desc.lower, upper=desc.upper,
        velocity_limit=desc.velocity_limit, rate_hz=config.rate_hz,
        fingerprint=desc.fingerprint(), modes=["realtime", "step", "trajectory", "feedforward"],
        parameters={"url": config.url, "limb": config.limb, "robot": identity.server,
                    **identity.parameters,
                    "watchdog_timeout_s": config.watchdog_timeout_s,
                    "reset_speed": config.reset_speed},
    )  # fmt: skip


class Handlers:
    """Query/subscription handlers (Node worker threads); the tick loop owns the arm."""

    def __init__(self, bridge: Bridge, desc: ArmDescription):
        self.bridge, self.desc = bridge, desc
        self.info: RobotInfo | None = None  # the endpoint's RobotInfo: the filter's ack

    def _lease(self, client: str, what: str):
        """The command lease held for one request; RequestRejected("busy") if another has it."""
        try:
            return self.bridge.lease.request(client, time.monotonic)
        except NotCommander as exc:
            raise RequestRejected(f"{what} {exc}", code="busy") from exc
        except ValueError as exc:
            raise RequestRejected(f"{what} refused: {exc}") from exc

    def commander_token(self, inst, present: bool) -> None:
        """ServiceWatcher callback: a departed holder frees the lease at once."""
        if not present:
            self.bridge.lease.token_gone(inst.instance)

    def _claim(self, client: str, what: str) -> bool:
        """A streamed command's lease check; False (logged once per client) if refused."""
        admitted, why = self.bridge.lease.admit(client, time.monotonic())
        if why:
            log.warning("%s %s", what, why)
        return admitted

    def command(self, msg: JointCommand, _key: str) -> None:
        if not self._claim(msg.client, f"command seq {msg.seq}"):
            return
        try:
            if not self.bridge.submit(msg.position, msg.seq, time.monotonic(), msg.fallback):
                log.debug("command seq %d dropped (stale, or a motion is playing)", msg.seq)
        except CommandRejected as exc:
            log.warning("refused command seq %d: %s", msg.seq, exc)

    def feedforward(self, msg: FeedforwardCommand, _key: str) -> None:
        if not self._claim(msg.client, f"feedforward index {msg.index}"):
            return
        try:
            if not self.bridge.submit_feedforward(msg, time.monotonic()):
                log.debug("feedforward index %d dropped (stale, or a motion is playing)", msg.index)
        except FeedforwardRejected as exc:
            log.warning("refused feedforward index %d: %s", msg.index, exc)

    def feedforward_filter(self, msg: FeedforwardFilter) -> RobotInfo:
        """The linear filter the playout runs when the client's learned q_f is late."""
        try:
            linear = LinearFilter.from_message(msg, len(self.desc.joint_names))
        except FeedforwardRejected as exc:
            raise RequestRejected(f"feedforward filter: {exc}") from exc
        with self._lease(msg.client, "feedforward filter"):
            self.bridge.set_feedforward_filter(linear)
        if self.info is None:
            raise RequestRejected("feedforward filter: the endpoint is still starting")
        return self.info

    def _state(self, m: Motion, i: int, seq: int) -> JointState:
        return JointState(
            seq=seq, stamp=now(), tick=self.bridge.tick_count, position=m.position[i],
            velocity=m.velocity[i], applied=m.applied[i], flags=m.flags[i], command_seq=seq,
        )  # fmt: skip

    def _checked(self, position: np.ndarray | None, what: str) -> np.ndarray:
        try:
            return self.bridge.filter.validate(self.desc.home if position is None else position)
        except CommandRejected as exc:
            raise RequestRejected(f"{what}: {exc}") from exc

    def step(self, msg: JointCommand) -> JointState:
        q = self._checked(msg.position, "step")
        with self._lease(msg.client, "step"):
            m = self.bridge.run(Motion(rows=q[None, :]))
        return self._state(m, 0, msg.seq)

    def reset(self, msg: ResetRequest) -> JointState:
        goal = self._checked(msg.position, "reset")
        try:
            with self._lease(msg.client, "reset"):
                m = self.bridge.move_to(goal)
        except MotionFailed as exc:
            raise RequestRejected(str(exc), code="internal") from exc
        if not m.settled:
            err = np.max(np.abs(m.position[-1] - m.rows[-1]))
            raise RequestRejected(
                f"arm not at rest at the reset pose after the settle timeout "
                f"(max error {err:.4f} rad)", code="internal",
            )  # fmt: skip
        last = m.last_state
        assert last is not None
        return JointState(
            seq=msg.seq, stamp=now(), tick=last.tick, position=last.position,
            velocity=last.velocity, applied=last.applied, flags=0,
        )  # fmt: skip

    def trajectory(self, msg: TrajectoryRequest) -> TrajectoryResponse:
        rows = np.asarray(msg.command, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != len(self.desc.joint_names) or len(rows) == 0:
            raise RequestRejected(f"command must be N x {len(self.desc.joint_names)}")
        t0 = time.monotonic()
        with self._lease(msg.client, "trajectory"):
            if msg.reset:
                start = ResetRequest(
                    seq=msg.seq, stamp=msg.stamp, position=msg.start, client=msg.client
                )
                self.reset(start)
            m = self.bridge.run(Motion(rows=rows))
        return TrajectoryResponse(
            seq=msg.seq, stamp=now(), position=np.array(m.position),
            velocity=np.array(m.velocity), applied=np.array(m.applied),
            flags=np.array(m.flags, dtype=np.int64), sim_seconds=time.monotonic() - t0,
        )  # fmt: skip


def serve(node: Node, bridge: Bridge, config: BridgeConfig):
    """Declare every robot endpoint for `bridge` on `node` and watch the commanders'
    liveliness; returns the state publisher. Call `node.announce()` afterwards."""
    desc = bridge.desc
    handlers = Handlers(bridge, desc)
    info = robot_info(config, bridge.arm.identity)
    dims = {"J": len(desc.joint_names)}
    robot = config.robot_id
    node.subscribe(keys.robot_command(robot), JointCommand, handlers.command, dims)
    node.subscribe(keys.robot_feedforward(robot), FeedforwardCommand, handlers.feedforward, dims)
    node.serve(keys.robot_info(robot), InfoRequest, lambda _r: info)
    handlers.info = info
    node.serve(
        keys.robot_feedforward_filter(robot), FeedforwardFilter, handlers.feedforward_filter, dims
    )
    node.serve(keys.robot_reset(robot), ResetRequest, handlers.reset, dims)
    node.serve(keys.robot_step(robot), JointCommand, handlers.step, dims, realtime=True)
    node.serve(keys.robot_trajectory(robot), TrajectoryRequest, handlers.trajectory, dims)
    node.watch(COMMANDER_SERVICE, on_change=handlers.commander_token)
    return node.publisher(keys.robot_state(robot))
