"""The bridge's motions on the robot endpoint contract: `BridgeBackend` is the Backend of
shared/robot_endpoint.py (the core checks the lease, faults and the pose policy first), and
`serve` declares every robot key for it through `serve_endpoint` (no argument parsing)."""

from __future__ import annotations

import logging
import time

import numpy as np

from services.rr_bridge.arm import ArmIdentity
from services.rr_bridge.bridge import Bridge, Motion, MotionFailed
from services.rr_bridge.config import BridgeConfig
from shared.feedforward_mode import FeedforwardRejected, LinearFilter
from shared.messages import (
    FeedforwardCommand,
    FeedforwardFilter,
    InfoRequest,
    JointCommand,
    JointState,
    RobotInfo,
    StopCommand,
    TrajectoryRequest,
    TrajectoryResponse,
    now,
)
from shared.robot_endpoint import EndpointCore, serve_endpoint
from shared.safety import CommandRejected
from shared.transport import Node, RequestRejected

log = logging.getLogger("flextrack.rr_bridge")


def robot_info(
    config: BridgeConfig,
    identity: ArmIdentity,
    endpoint: EndpointCore | None = None,
    extra: dict | None = None,
) -> RobotInfo:
    """The arm the robot's own report matched (`identity.match_arm`): its names, limits and
    fingerprint; the robot's report, the bridge settings and any fault as parameters."""
    endpoint = endpoint or EndpointCore(
        config.robot_id, "bridge", identity.desc, config.rate_hz, config.lease_timeout_s
    )
    return endpoint.info({
        "url": config.url, "limb": config.limb, "robot": identity.server, **identity.parameters,
        "watchdog_timeout_s": config.watchdog_timeout_s, "reset_speed": config.reset_speed,
        **(extra or {}),
    })  # fmt: skip


class BridgeBackend:
    """The motions of the endpoint contract on a real arm (Node worker threads; the tick
    loop owns the arm)."""

    def __init__(self, bridge: Bridge, config: BridgeConfig):
        self.bridge, self.config = bridge, config

    def info_parameters(self) -> dict:
        return {"ticks": self.bridge.tick_count, "stale_samples": self.bridge.stale_count,
                "velocity_scale": self.bridge.speed_scale}  # fmt: skip

    def info(self, _req: InfoRequest) -> RobotInfo:
        b = self.bridge
        return robot_info(self.config, b.arm.identity, b.endpoint, self.info_parameters())

    def take_command(self, msg: JointCommand) -> None:
        try:
            if not self.bridge.submit(msg.position, msg.seq, time.monotonic(), msg.fallback):
                log.debug("command seq %d dropped (stale, or a motion is playing)", msg.seq)
        except CommandRejected as exc:
            log.warning("refused command seq %d: %s", msg.seq, exc)

    def take_feedforward(self, msg: FeedforwardCommand) -> None:
        try:
            if not self.bridge.submit_feedforward(msg, time.monotonic()):
                log.debug("feedforward index %d dropped (stale, or a motion is playing)", msg.index)
        except FeedforwardRejected as exc:
            log.warning("refused feedforward index %d: %s", msg.index, exc)

    def take_feedforward_filter(self, msg: FeedforwardFilter) -> RobotInfo:
        """The linear filter the playout runs when the client's learned q_f is late."""
        try:
            linear = LinearFilter.from_message(msg, len(self.bridge.desc.joint_names))
        except FeedforwardRejected as exc:
            raise RequestRejected(f"feedforward filter: {exc}") from exc
        self.bridge.set_feedforward_filter(linear)
        return self.info(InfoRequest())

    def take_stop(self, msg: StopCommand) -> None:
        """robot/stop (no lease): a feedforward stream of msg.source holds, or resumes."""
        self.bridge.stop(msg.hold, msg.source)

    def _run(self, motion: Motion) -> Motion:
        try:
            return self.bridge.run(motion)
        except MotionFailed as exc:
            raise RequestRejected(str(exc), code="fault" if motion.failed else "internal") from exc

    def play_step(self, msg: JointCommand) -> JointState:
        try:
            q = self.bridge.filter.validate(msg.position)
        except CommandRejected as exc:
            raise RequestRejected(f"step: {exc}") from exc
        m = self._run(Motion(rows=q[None, :]))
        return JointState(
            seq=msg.seq, stamp=now(), tick=self.bridge.tick_count, position=m.position[0],
            velocity=m.velocity[0], applied=m.applied[0], flags=m.flags[0], command_seq=msg.seq,
        )  # fmt: skip

    def play_reset(self, goal: np.ndarray) -> JointState:
        """A slow move to `goal` (checked by the core), then at rest: the reset motion."""
        try:
            m = self.bridge.move_to(goal)
        except MotionFailed as exc:
            code = "fault" if self.bridge.endpoint.fault else "internal"
            raise RequestRejected(str(exc), code=code) from exc
        if not m.settled:
            err = np.max(np.abs(m.position[-1] - m.rows[-1]))
            raise RequestRejected(
                f"arm not at rest at the reset pose after the settle timeout "
                f"(max error {err:.4f} rad)", code="internal",
            )  # fmt: skip
        last = m.last_state
        assert last is not None
        return JointState(
            seq=0, stamp=now(), tick=last.tick, position=last.position,
            velocity=last.velocity, applied=last.applied, flags=0,
        )  # fmt: skip

    def play_trajectory(
        self, msg: TrajectoryRequest, start: np.ndarray | None
    ) -> TrajectoryResponse:
        rows = np.asarray(msg.command, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != len(self.bridge.desc.joint_names):
            raise RequestRejected(f"command must be N x {len(self.bridge.desc.joint_names)}")
        t0 = time.monotonic()
        if start is not None:
            self.play_reset(start)
        m = self._run(Motion(rows=rows))
        return TrajectoryResponse(
            seq=msg.seq, stamp=now(), position=np.array(m.position),
            velocity=np.array(m.velocity), applied=np.array(m.applied),
            flags=np.array(m.flags, dtype=np.int64), sim_seconds=time.monotonic() - t0,
        )  # fmt: skip


def serve(node: Node, bridge: Bridge, config: BridgeConfig):
    """Declare every robot endpoint for `bridge` on `node` and watch the commanders'
    liveliness; returns the state publisher. Call `node.announce()` afterwards."""
    bridge.endpoint.instance = bridge.endpoint.instance or node.instance
    backend = BridgeBackend(bridge, config)
    return serve_endpoint(node, bridge.endpoint, backend, backend.info)
