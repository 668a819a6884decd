"""The robot endpoint contract's one implementation of what every robot endpoint shares
(docs/protocol.md, "Robot endpoint contract"): the emulator (services/robot_emulator) and the
Robot Raconteur bridge (services/rr_bridge) both serve through `EndpointCore` and
`serve_endpoint`, and supply only their motions (advance one tick, play a motion).

What lives here, once:

- the contract's constants: `WATCHDOG_TIMEOUT_S` (hold after 0.2 s without commands),
  `LEASE_TIMEOUT_S` (1.0 s), `RATE_HZ`, `MODES`, `MAX_TRAJECTORY_TICKS`, `STALE_STATE_S`;
- the keys served (`serve_endpoint`: robot/{command,feedforward,stop,state,step,trajectory,
  reset,info,lease,feedforward_filter}) and the commanders' liveliness watch;
- the command lease with its secret token (shared/command_lease.py) for every commanding
  message, and `robot/lease` that grants it;
- the pose policy: a pose the robot is asked to rest at (reset, a trajectory's start) must be
  J finite values inside the joint limits, else the request is refused naming the joints
  (never clamped: a client that asks for a pose it cannot get must know). Commands (stream,
  step, trajectory rows) are clamped and rate-limited by the safety filter and flagged;
- faults: `set_fault(reason)` (link lost, e-stop, disabled, error, stale robot-side state)
  makes the endpoint refuse every command (code "fault", streams dropped), flag every state
  FLAG_FAULT and report the reason in `robot/info` parameters["fault"], until `clear_fault`;
- state numbering: published states count up by one (`seq`), the backend stamps its tick;
- staleness: `StaleWatch` judges a robot-side state by the robot's own timestamp (bound
  `STALE_STATE_S`), for the bridge's adapters and the emulator alike;
- `RobotInfo`: names, limits, fingerprint, modes, and the endpoint's liveliness instance.

    core = EndpointCore(robot_id="baxter", kind="bridge", arm=desc, instance=node.instance)
    serve_endpoint(node, core, backend)      # backend: reset/step/trajectory/command/...
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from shared import keys
from shared.command_lease import (
    COMMANDER_SERVICE,
    DEFAULT_LEASE_TIMEOUT_S,
    CommandLease,
    NotCommander,
)
from shared.messages import (
    FLAG_FAULT,
    FLAG_NOT_COMMANDER,
    FeedforwardCommand,
    FeedforwardFilter,
    InfoRequest,
    JointCommand,
    JointState,
    LeaseGrant,
    LeaseRequest,
    ResetRequest,
    RobotInfo,
    StopCommand,
    TrajectoryRequest,
    TrajectoryResponse,
    now,
)
from shared.transport import RequestRejected

log = logging.getLogger("flextrack.robot_endpoint")

RATE_HZ = 100.0  # command and measurement rate: Baxter's joint command rate
WATCHDOG_TIMEOUT_S = 0.2  # hold the last setpoint after this long without a command (Baxter's)
LEASE_TIMEOUT_S = DEFAULT_LEASE_TIMEOUT_S  # a silent lease holder loses it after this long
MODES = ("realtime", "step", "trajectory", "feedforward")
MAX_TRAJECTORY_TICKS = 10_000  # rows of one trajectory request (100 s of motion)
# A robot-side state whose own timestamp has not moved for this long is stale (a driver may
# count its seqno on over a repeated sample, ROS down behind it): the endpoint faults, and the
# fault clears when the timestamp moves again (StaleWatch)
STALE_STATE_S = 0.25


class ArmLike(Protocol):
    """The parts of a shared.robot_description.ArmDescription an endpoint reports."""

    robot_model: str
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray

    @property
    def home(self) -> np.ndarray: ...

    def fingerprint(self) -> str: ...


class Backend(Protocol):
    """What an endpoint supplies: its motions. The core has checked the lease, the fault
    state and the pose policy before any of these runs."""

    def play_reset(self, q0: np.ndarray) -> JointState: ...

    def play_step(self, cmd: JointCommand) -> JointState: ...

    def play_trajectory(
        self, req: TrajectoryRequest, start: np.ndarray | None
    ) -> TrajectoryResponse: ...

    def take_command(self, cmd: JointCommand) -> None: ...

    def take_feedforward(self, cmd: FeedforwardCommand) -> None: ...

    def take_feedforward_filter(self, msg: FeedforwardFilter) -> RobotInfo: ...

    def take_stop(self, cmd: StopCommand) -> None: ...

    def info_parameters(self) -> dict: ...


class StaleWatch:
    """Staleness of the robot-side state by the robot's own timestamp (its clock, its tick:
    never a seqno alone), for every endpoint: the bridge's standard-robot adapter feeds it the
    driver's `ts`, the emulator its sensor's sample tick. Pure (the clock is passed in)."""

    def __init__(self, bound_s: float = STALE_STATE_S):
        self.bound_s = bound_s
        self._stamp: float | None = None
        self._moved = -np.inf

    def observe(self, stamp: float, now_s: float) -> tuple[bool, str]:
        """(the sample is new: its stamp moved since the last call, why the state is stale
        beyond the bound or "")."""
        if stamp != self._stamp:
            self._stamp, self._moved = stamp, now_s
            return True, ""
        age = now_s - self._moved
        if age > self.bound_s:
            return False, f"robot state stale: its own timestamp has not moved for {age:.2f} s"
        return False, ""


class EndpointCore:
    """Lease, pose policy, faults, state numbering and info of one robot endpoint.
    Thread-safe (the lease has its own lock; the fault is one attribute)."""

    def __init__(
        self,
        robot_id: str,
        kind: str,
        arm: ArmLike,
        rate_hz: float = RATE_HZ,
        lease_timeout_s: float = LEASE_TIMEOUT_S,
        instance: str = "",
        modes: tuple[str, ...] = MODES,
    ):
        self.robot_id, self.kind, self.arm, self.rate_hz = robot_id, kind, arm, rate_hz
        self.instance, self.modes = instance, modes
        self.lease = CommandLease(lease_timeout_s)
        self.lower = np.asarray(arm.lower, dtype=float)
        self.upper = np.asarray(arm.upper, dtype=float)
        self.fault = ""  # why the endpoint refuses commands ("" when it does not)
        self.faults = 0  # faults seen since start
        self._state_seq = 0  # published states: +1 each, so a subscriber counts losses
        self._reported: set[str] = set()  # streamed-command refusals already logged

    # faults ------------------------------------------------------------------------------
    def set_fault(self, reason: str) -> None:
        """Refuse every command until `clear_fault` (logged once per new reason)."""
        if reason != self.fault:
            log.error("robot %s faulted: %s; commands refused, arm held", self.robot_id, reason)
            self.faults += 1
        self.fault = reason

    def clear_fault(self) -> None:
        if self.fault:
            log.warning("robot %s fault cleared (was: %s)", self.robot_id, self.fault)
        self.fault = ""

    def _check_fault(self, what: str) -> None:
        if self.fault:
            raise RequestRejected(f"{what} refused: robot faulted: {self.fault}", code="fault")

    # pose policy -------------------------------------------------------------------------
    def check_pose(self, q: Any, what: str) -> np.ndarray:
        """The one pose policy: J finite values inside the joint limits, else refused."""
        try:
            q = np.asarray(q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise RequestRejected(f"{what} is not numeric: {exc}") from exc
        if q.shape != self.lower.shape or not np.all(np.isfinite(q)):
            raise RequestRejected(f"{what} must be {len(self.lower)} finite joint values (rad)")
        out = [
            f"{n} {v:.4f} not in [{lo:.4f}, {hi:.4f}]"
            for n, v, lo, hi in zip(self.arm.joint_names, q, self.lower, self.upper, strict=True)
            if not lo <= v <= hi
        ]
        if out:
            raise RequestRejected(
                f"{what} is outside the joint limits ({'; '.join(out)}): refused, not clamped"
            )
        return q

    # the lease ---------------------------------------------------------------------------
    def lease_for(self, msg: Any, what: str):
        """The lease held for one commanding request (checked against its signature);
        RequestRejected "fault" while faulted, "busy" if another client holds it."""
        self._check_fault(what)
        try:
            return self.lease.request(msg.client, time.monotonic, msg)
        except NotCommander as exc:
            raise RequestRejected(f"{what} {exc}", code="busy") from exc
        except ValueError as exc:
            raise RequestRejected(f"{what} refused: {exc}") from exc

    def admit(self, msg: Any, what: str) -> bool:
        """A streamed command's lease and fault check; False (logged once) if refused."""
        if self.fault:
            if msg.client not in self._reported:
                self._reported.add(msg.client)
                log.warning("%s refused: robot faulted: %s", what, self.fault)
            return False
        admitted, why = self.lease.admit(msg.client, time.monotonic(), msg)
        if why:
            log.warning("%s %s", what, why)
        return admitted

    def grant(self, req: LeaseRequest) -> LeaseGrant:
        """robot/lease: the secret token of the lease, to the claimant only (granted while
        faulted too: the commands it signs are refused until the fault clears)."""
        try:
            token = self.lease.grant(req.client, time.monotonic(), req.token)
        except NotCommander as exc:
            raise RequestRejected(f"lease {exc}", code="busy") from exc
        except ValueError as exc:
            raise RequestRejected(f"lease refused: {exc}") from exc
        return LeaseGrant(
            seq=req.seq, stamp=now(), client=req.client, token=token,
            timeout_s=self.lease.timeout_s,
        )  # fmt: skip

    def commander_token(self, client: str, present: bool) -> None:
        """A commander's liveliness token came or went (ServiceWatcher callback)."""
        if not present:
            self.lease.token_gone(client)
            self._reported.clear()

    # states ------------------------------------------------------------------------------
    def stamp(self, state: JointState) -> JointState:
        """`state` with the lease holder, FLAG_NOT_COMMANDER after a refusal and FLAG_FAULT."""
        if self.lease.take_refused():
            state.flags |= FLAG_NOT_COMMANDER
        if self.fault:
            state.flags |= FLAG_FAULT
        state.commander = self.lease.current(time.monotonic())
        return state

    def published(self, state: JointState) -> JointState:
        """A state for robot/state: numbered one by one, then stamped."""
        self._state_seq += 1
        state.seq = self._state_seq
        return self.stamp(state)

    # requests ----------------------------------------------------------------------------
    def reset(self, req: ResetRequest, backend: Backend) -> JointState:
        q0 = self.arm.home if req.position is None else self.check_pose(req.position, "reset pose")
        with self.lease_for(req, "reset"):
            return self.stamp(backend.play_reset(q0))

    def step(self, cmd: JointCommand, backend: Backend) -> JointState:
        with self.lease_for(cmd, "step"):
            return self.stamp(backend.play_step(cmd))

    def trajectory(self, req: TrajectoryRequest, backend: Backend) -> TrajectoryResponse:
        n = len(req.command)
        if not 1 <= n <= MAX_TRAJECTORY_TICKS:
            raise RequestRejected(
                f"trajectory needs 1..{MAX_TRAJECTORY_TICKS} rows, got {n}: split a longer one "
                "into requests with reset=False"
            )
        start = None
        if req.reset:
            start = self.arm.home if req.start is None else self.check_pose(req.start, "start")
        elif req.start is not None:
            raise RequestRejected("start given with reset=False: set reset=True to use it")
        with self.lease_for(req, "trajectory"):
            return backend.play_trajectory(req, start)

    def command(self, cmd: JointCommand, backend: Backend) -> None:
        if self.admit(cmd, f"real-time command seq {cmd.seq}"):
            backend.take_command(cmd)

    def feedforward(self, cmd: FeedforwardCommand, backend: Backend) -> None:
        if self.admit(cmd, f"feedforward command index {cmd.index}"):
            backend.take_feedforward(cmd)

    def stop(self, cmd: StopCommand, backend: Backend) -> None:
        """robot/stop: hold (or resume) a feedforward stream whose source sent it. It can only
        ever hold the arm, so it needs no lease and is taken while faulted too."""
        backend.take_stop(cmd)

    def feedforward_filter(self, msg: FeedforwardFilter, backend: Backend) -> RobotInfo:
        """robot/feedforward_filter: the linear q_f a late learned one falls back to."""
        with self.lease_for(msg, "feedforward filter"):
            return backend.take_feedforward_filter(msg)

    def info(self, parameters: dict | None = None, seq: int = 0) -> RobotInfo:
        params = {"watchdog_timeout_s": WATCHDOG_TIMEOUT_S, "lease_timeout_s": self.lease.timeout_s,
                  **(parameters or {}), "fault": self.fault, "faults": self.faults}  # fmt: skip
        a = self.arm
        return RobotInfo(
            seq=seq, stamp=now(), robot_id=self.robot_id, model=a.robot_model, kind=self.kind,
            joint_names=list(a.joint_names), lower=self.lower, upper=self.upper,
            velocity_limit=np.asarray(a.velocity_limit, float), rate_hz=self.rate_hz,
            fingerprint=a.fingerprint(), modes=list(self.modes), parameters=params,
            instance=self.instance,
        )  # fmt: skip


def serve_endpoint(
    node: Any, core: EndpointCore, backend: Backend, info: Callable[[InfoRequest], RobotInfo]
) -> Any:
    """Declare every robot endpoint key for `core` + `backend` on `node` (a
    shared.transport.Node) and watch the commanders' liveliness; returns the robot/state
    publisher. Call `node.announce()` afterwards. `info` answers robot/info."""
    robot = core.robot_id
    dims = {"J": len(core.arm.joint_names)}
    node.subscribe(keys.robot_command(robot), JointCommand,
                   lambda m, _k="": core.command(m, backend), dims=dims)  # fmt: skip
    node.subscribe(keys.robot_feedforward(robot), FeedforwardCommand,
                   lambda m, _k="": core.feedforward(m, backend), dims=dims)  # fmt: skip
    node.subscribe(keys.robot_stop(robot), StopCommand,
                   lambda m, _k="": core.stop(m, backend), dims=None)  # fmt: skip
    node.serve(keys.robot_step(robot), JointCommand, lambda m: core.step(m, backend), dims=dims,
               realtime=True)  # fmt: skip
    node.serve(keys.robot_trajectory(robot), TrajectoryRequest,
               lambda m: core.trajectory(m, backend), dims=dims)  # fmt: skip
    node.serve(keys.robot_reset(robot), ResetRequest, lambda m: core.reset(m, backend), dims=dims)
    node.serve(keys.robot_lease(robot), LeaseRequest, core.grant)
    node.serve(keys.robot_feedforward_filter(robot), FeedforwardFilter,
               lambda m: core.feedforward_filter(m, backend), dims=dims)  # fmt: skip
    # read-only: a flood of info queries costs a cached reply each (20 ms old at most), and
    # a deep ring keeps a legitimate query behind the flood instead of dropping it
    node.serve(keys.robot_info(robot), InfoRequest, info, dims=dims, cache_s=0.02, depth=1024)
    node.watch(COMMANDER_SERVICE, on_change=lambda inst, p: core.commander_token(inst.instance, p))
    return node.publisher(keys.robot_state(robot))
