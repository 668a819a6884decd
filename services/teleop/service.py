"""The teleop service: a thin Zenoh adapter around `TeleopController`.

Every 10 ms (drift-free, `shared.periodic`) it reads the newest twist (a subscription to
keys.teleop_twist, or a local input source), solves the QP, integrates q_d and publishes a
DesiredSetpoint on keys.teleop_desired (with the tick's status). keys.teleop_reset
(ResetRequest -> DesiredSetpoint) restarts it at a pose, e.g. the robot's measured one.
Malformed Twist samples (bad bytes, NaN, wrong size) are logged and dropped by the
subscription; the loop never stops for them.

Stop now (services/teleop/stop.py): the tick the input stops moving the arm it sends a
StopCommand on keys.robot_stop, which the robot obeys at once, ahead of the ~290 ms reference
delay; it restarts q_d where the held arm is (its JointState), and sends a resume the
tick motion starts again. A network twist that asks for no motion (a key let go, Space) sends
the hold from the twist's own worker thread as it arrives, not at the next tick.

`run_script` (offline, deterministic q_d of a scripted session) lives in
`services.teleop.controller` and is re-exported here for the experiments.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from services.teleop.config import TeleopConfig
from services.teleop.controller import ScriptRun, TeleopController, run_script, setpoint_message
from services.teleop.inputs import InputSource, LatestTwist, ScriptSource
from services.teleop.jog import FRAMES, is_joint_jog, jog_tick, tool_to_base
from services.teleop.stop import StopGate, commands_motion, input_still
from shared import keys
from shared.codec import encode
from shared.messages import (
    DesiredSetpoint,
    InfoRequest,
    JointState,
    ResetRequest,
    StopCommand,
    TeleopInfo,
    Twist,
    now,
)
from shared.periodic import LoopStats, run_periodic
from shared.robot_description import ArmDescription
from shared.transport import Node, RequestRejected

OnPublish = Callable[[DesiredSetpoint], None]

__all__ = ["ScriptRun", "TeleopService", "run_script"]
log = logging.getLogger("flextrack.teleop")


class TeleopService:
    """Wires a TeleopController to a Node: input in, q_d out, reset queryable."""

    def __init__(
        self,
        node: Node,
        arm: ArmDescription,
        config: TeleopConfig,
        source: InputSource | None = None,
        start: np.ndarray | None = None,
        exit_at_end: bool = False,
        on_publish: OnPublish | None = None,
        stop_robot: bool = True,
    ):
        self.node = node
        self.on_publish = on_publish  # e.g. the screen's Monitor: sees every q_d sent
        self.arm = arm
        self.config = config
        self.controller = TeleopController(arm, config, start)
        self._lock = threading.Lock()  # the reset queryable and the tick share the controller
        self.latest = LatestTwist()
        self.source: InputSource = source if source is not None else self.latest
        self.exit_at_end = exit_at_end
        self._pub = None
        self._statuses: dict[str, int] = {}
        self._last_status = ""
        self._source_failing = False  # log a failing input device once, not 100 times a second
        self.stats = LoopStats()  # the 100 Hz loop's, read by the info queryable while it runs
        self.stop_robot = stop_robot  # send StopCommands when the input stops (stop.py)
        self.stop_gate = StopGate()
        self._stop_lock = threading.Lock()  # the gate: the tick and the twist's thread
        self._stop_pub = None
        self._robot_state: JointState | None = None  # newest, for the held pose

    def declare(self) -> None:
        """Declare every endpoint, then announce liveliness (service name 'teleop')."""
        robot = self.node.robot
        self._pub = self.node.publisher(keys.teleop_desired(robot))
        if self.source is self.latest:
            self.node.subscribe(
                keys.teleop_twist(robot), Twist, self._on_twist, dims=None, latest_only=True
            )
        if self.stop_robot:
            self._stop_pub = self.node.publisher(keys.robot_stop(robot))
            self.node.subscribe(
                keys.robot_state(robot), JointState, self._on_state, dims={"J": self.arm.dof},
                latest_only=True,
            )  # fmt: skip
        self.node.serve(keys.teleop_reset(robot), ResetRequest, self._on_reset, dims={"J": 7})
        # read-only, as robot/info: a flood costs a cached reply each
        self.node.serve(keys.teleop_info(robot), InfoRequest, self.info, cache_s=0.02, depth=1024)
        self.node.announce()

    def info(self, _req: InfoRequest | None = None) -> TeleopInfo:
        """The loop's counters since start: a client (bench realtime, status) tells a gap in
        q_d that the teleop skipped from one lost on the way."""
        st = self.stats
        params: dict = {
            "ticks": st.ticks, "missed": st.missed, "skipped": st.skipped,
            "max_late_ms": 1e3 * st.max_late_s, "catch_up_ticks": self.config.catch_up_ticks,
            "stops": self.stop_gate.stops,
        }  # fmt: skip
        statuses = dict(self._statuses)  # a copy: the loop thread adds to it meanwhile
        params |= {f"status_{k}": v for k, v in statuses.items()}
        source = "network" if self.source is self.latest else type(self.source).__name__
        return TeleopInfo(
            seq=self.node.next_seq(), stamp=now(), instance=getattr(self.node, "instance", ""),
            rate_hz=self.config.rate_hz, source=source, parameters=params,
        )  # fmt: skip

    def _on_twist(self, msg: Twist, _key: str) -> None:
        joints = msg.joint_velocity
        bad_jog = joints is not None and (
            np.shape(joints) != (self.arm.dof,) or not np.all(np.isfinite(joints))
        )
        if msg.frame not in FRAMES or bad_jog:
            log.debug("dropped a twist with frame %r / joint jog %s", msg.frame, joints)
            return  # the input times out: v_d = 0, as for any malformed twist
        self.latest.put(msg.twist, msg.deadman, joints=joints, frame=msg.frame, home=msg.home)
        if self.stop_robot and input_still(msg.deadman, msg.twist, joints, msg.home):
            with self._stop_lock:
                if self.stop_gate.input_stopped():
                    self._send_stop(True)

    def _step(self, sample, now_s: float):
        """A joint jog / home move integrates q_d directly; anything else (a tool-frame twist
        turned into the base frame) goes through the controller's QP (under the lock)."""
        if is_joint_jog(sample, now_s, self.config):
            tick = jog_tick(self.controller.q_d, sample, self.arm, self.config)
            self.controller.q_d = tick.q_d.copy()
            return tick
        if sample is not None:
            sample = tool_to_base(sample, self.arm, self.controller.q_d)
        return self.controller.step(sample, now_s)

    def _on_state(self, msg: JointState, _key: str) -> None:
        self._robot_state = msg

    def _send_stop(self, hold: bool) -> None:
        if self._stop_pub is not None:
            msg = StopCommand(seq=self.node.next_seq(), stamp=now(), hold=hold,
                              source=getattr(self.node, "instance", ""))  # fmt: skip
            self._stop_pub.put(encode(msg))

    def _stop_order(self, moving: bool) -> None:
        """Hold / resume the robot ahead of the reference; restart q_d at its held pose.
        A tick that moved on a twist older than a still one that has arrived since (the
        twist's thread already sent the hold) is not motion: no resume for it."""
        with self._stop_lock:
            if moving and self.source is self.latest:
                newest = self.latest.read(0.0)
                moving = newest is None or not input_still(
                    newest.deadman, newest.twist, getattr(newest, "joints", None),
                    getattr(newest, "home", False),
                )  # fmt: skip
            order = self.stop_gate.tick(moving)
            if order is not None:
                self._send_stop(order)
            pose = self.stop_gate.held_pose(self._robot_state)
        if pose is not None:
            with self._lock:
                self.controller.q_d = np.clip(pose, self.arm.lower, self.arm.upper)

    def _on_reset(self, req: ResetRequest) -> DesiredSetpoint:
        try:
            with self._lock:
                q = self.controller.reset(req.position)
        except ValueError as exc:
            raise RequestRejected(str(exc)) from exc
        log.info("reset to %s", np.round(q, 4))
        return DesiredSetpoint(
            seq=self.node.next_seq(), stamp=now(), position=q,
            joint_velocity=np.zeros(self.arm.dof), status="ok",
        )  # fmt: skip

    def tick(self, index: int, now_s: float) -> bool:
        """One 100 Hz tick: returns True when a finished script should end the service."""
        try:
            sample = self.source.read(now_s)
            self._source_failing = False
        except Exception as exc:  # an unplugged device is a lost input stream, not a crash
            if not self._source_failing:
                log.warning("input source failed: %s: %s", type(exc).__name__, exc)
            self._source_failing = True
            sample = None
        with self._lock:
            tick = self._step(sample, now_s)
        if self.stop_robot:
            self._stop_order(commands_motion(tick.status, tick.v_d))
        msg = setpoint_message(index, tick, self.controller, getattr(self.node, "instance", ""))
        if self._pub is not None:
            self._pub.put(encode(msg))
        if self.on_publish is not None:
            self.on_publish(msg)
        self._statuses[tick.status] = self._statuses.get(tick.status, 0) + 1
        if tick.status != self._last_status:
            log.info("tick %d: status %s %s", index, tick.status, tick.detail)
            self._last_status = tick.status
        if getattr(self.source, "quit_requested", False):  # q / Ctrl-C on the keyboard
            log.info("quit from the input device")
            return True
        return (
            self.exit_at_end
            and isinstance(self.source, ScriptSource)
            and self.source.finished(now_s)
        )

    def run(self, duration_s: float | None = None) -> LoopStats:
        """Tick until SIGINT/SIGTERM (node.stop), duration_s, or the end of a script with
        exit_at_end. Returns the loop's deadline statistics."""
        stats = run_periodic(
            self.tick,
            self.config.dt,
            lambda: self.node.stopping,
            duration_s,
            max_catch_up=self.config.catch_up_ticks,
            record_work=False,
            stats=self.stats,
            name="teleop",
        )
        log.info("teleop stopped: %s statuses %s", stats.summary(), self._statuses)
        return stats
