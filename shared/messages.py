"""Every message that crosses a process boundary, as a versioned dataclass.

Symbols in array shapes: J = joints (7 for Baxter's arm), N = samples of a trajectory.
Every message carries `seq` (sender's sequence number) and `stamp` (sender's wall clock,
seconds since the epoch). Bump a message's version whenever its fields change meaning;
receivers refuse versions they do not speak (see `shared.codec.decode`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from shared.codec import array_field, message

# Bits of JointState.flags / TrajectoryResponse.flags: what the robot's safety layer did.
FLAG_CLAMPED = 1  # a commanded position was outside the joint limits and was clamped
FLAG_RATE_LIMITED = 2  # a per-tick setpoint jump exceeded the velocity limit and was limited
FLAG_WATCHDOG_HOLD = 4  # no command within the timeout: holding the last position
FLAG_STALE_DROPPED = 8  # a command with an old sequence number was dropped
FLAG_FEEDFORWARD_LATE = 16  # q_f missed this tick, the baseline q_f = q_d was used: feedforward
# mode (the robot saw it) or a JointCommand its sender marked `fallback`
FLAG_STALE_STATE = 32  # the measurement is the previous tick's sample again (bridge: the
# server had no new one), so it is one period older than the tick
FLAG_NOT_COMMANDER = 64  # a command from a client that does not hold the lease was refused
FLAG_FEEDFORWARD_LINEAR = 128  # with FLAG_FEEDFORWARD_LATE: the q_f played was the robot's own
# linear filter's (FeedforwardFilter) on the reference it holds, not the baseline q_f = q_d
FLAG_FAULT = 256  # the robot is faulted (link lost, e-stop, disabled, error, stale state):
# it refuses every command and holds; robot/info parameters["fault"] says why
FLAG_STOPPED = 512  # feedforward mode: a StopCommand holds the arm at its pose (law and q_f off)


def now() -> float:
    return time.time()


# --- robot endpoint (emulator or a real-robot bridge) -------------------------------------


@message("JointCommand", 2)
@dataclass
class JointCommand:
    """Joint position setpoint q_c (rad). Real-time stream and lockstep step request.

    `client` names the sender for the command lease (docs/protocol.md): one client at a
    time commands a robot; its liveliness token keys.alive(robot, "commander", client)
    ends the lease the moment it stops or dies."""

    seq: int
    stamp: float
    position: np.ndarray = array_field(("J",))
    client: str = ""  # commander id ([A-Za-z0-9_-], <= 64 chars); "" is refused
    fallback: bool = False  # computed without q_f (baseline): FLAG_FEEDFORWARD_LATE on state
    auth: str = ""  # shared.command_lease.sign(msg, lease token): proves the lease holder


@message("JointState", 2)
@dataclass
class JointState:
    """Measured link-side state, and the command the robot actually applied after safety."""

    seq: int
    stamp: float
    tick: int  # robot's own 100 Hz tick counter since start/reset
    position: np.ndarray = array_field(("J",))  # measured link positions q, rad
    velocity: np.ndarray = array_field(("J",))  # measured link velocities, rad/s
    applied: np.ndarray = array_field(("J",))  # setpoint after clamping and rate limiting, rad
    flags: int = 0  # FLAG_* bits for the command applied at this tick
    command_seq: int = -1  # seq of the command applied (-1: none); feedforward mode: index n
    commander: str = ""  # client holding the command lease ("" when nobody does)


@message("FeedforwardCommand", 3)
@dataclass
class FeedforwardCommand:
    """Feedforward command mode (shared/feedforward_mode.py): reference sample n for the law
    q_c(n) = q_f(n) - k (q - q_d(n - 1)), run by the robot at its own tick. Sent first with
    q_d(n) alone, as soon as it is known, then again with q_f(n); the robot buffers by index."""

    seq: int
    stamp: float
    index: int  # reference sample n (increasing within a stream)
    desired: np.ndarray = array_field(("J",))  # q_d(n), rad
    feedforward: np.ndarray | None = array_field(("J",), optional=True)  # q_f(n), rad; None: later
    gain: float = 0.0  # k of the feedback term
    delay: int = 0  # playout delay: ticks from q_d(n)'s arrival to applying n (read at start)
    client: str = ""  # commander id for the command lease, as in JointCommand
    auth: str = ""  # shared.command_lease.sign(msg, lease token): proves the lease holder
    source: str = ""  # the teleop instance whose q_d the stream plays: only its StopCommands
    # hold the stream (read at start); "" (a replay, a study): no stop holds it


@message("StopCommand", 1)
@dataclass
class StopCommand:
    """Stop now (hold=True) or resume (hold=False), ahead of the buffered reference.

    The teleop service sends it the tick its input stops (a key released, Space) and the
    tick motion resumes. A robot playing a feedforward stream holds the pose it measures at
    its next tick, feedforward off, flagging FLAG_STOPPED, and keeps consuming the buffer;
    on resume it plays the reference again from the sample due `delay` ticks later (the one
    sent with the resume). Only a stream whose FeedforwardCommand.source is this `source`
    obeys (a replay of a recorded run does not stop when someone lets go of a key); anything
    else ignores it. It can only ever hold the arm, so no command lease is needed; repeats
    are harmless (idempotent)."""

    seq: int
    stamp: float
    hold: bool = True
    source: str = ""  # the teleop instance that sent it


@message("FeedforwardFilter", 1)
@dataclass
class FeedforwardFilter:
    """A linear filter the robot runs on the reference it already holds when the learned q_f(n)
    misses its tick (shared/feedforward_mode.py, LinearFilter): with x(k) = q_d(k) - in_mean,

        q_f(n) = bias + sum_t taps[:, t, :] @ x(n + t - anchor)                 t = 0 .. T - 1
                      + sum_k memory_taps[:, k, :] @ (m_k(n - anchor) - in_mean)  k = 0 .. K - 1

    m_k the causal exponential averages of q_d over the stream (time constants memory_s at
    rate_hz, m_k(-1) = q_d(first); services/inference/memory.py), K = 0 without them.
    Self-describing: `kind` names the form ("fir": the above); a later kind may add fields
    and an endpoint refuses a kind it does not know. Sent by the stream's client before its
    stream (queryable keys.robot_feedforward_filter); `taps` None clears it."""

    seq: int
    stamp: float
    taps: np.ndarray | None = array_field(("J", "T", "J"), optional=True)  # out, window, in
    bias: np.ndarray | None = array_field(("J",), optional=True)  # rad
    in_mean: np.ndarray | None = array_field(("J",), optional=True)  # rad
    memory_taps: np.ndarray | None = array_field(("J", "K", "J"), optional=True)  # out, k, in
    memory_s: np.ndarray | None = array_field(("K",), optional=True)  # time constants, s
    rate_hz: float = 100.0  # the reference's sample rate the averages run at
    anchor: int = 0  # window row of sample n: T - 1 - anchor future samples are used
    kind: str = "fir"
    model: str = ""  # provenance, e.g. "linear <checkpoint fingerprint>"
    client: str = ""  # commander id: the filter serves this client's streams only
    auth: str = ""  # shared.command_lease.sign(msg, lease token): proves the lease holder


@message("TrajectoryRequest", 2)
@dataclass
class TrajectoryRequest:
    """Lockstep trajectory: play q_c (N x J, one row per 100 Hz tick) as fast as possible.

    With `reset` the robot first rests at `start` (default: its home pose) with motor and
    link settled; otherwise it continues from its current state.
    """

    seq: int
    stamp: float
    command: np.ndarray = array_field(("N", "J"))
    start: np.ndarray | None = array_field(("J",), optional=True)
    reset: bool = True
    client: str = ""  # commander id: refused while another client holds the lease
    auth: str = ""  # shared.command_lease.sign(msg, lease token): proves the lease holder


@message("TrajectoryResponse", 1)
@dataclass
class TrajectoryResponse:
    """Row i is the state one tick after command row i was sent."""

    seq: int
    stamp: float
    position: np.ndarray = array_field(("N", "J"))
    velocity: np.ndarray = array_field(("N", "J"))
    applied: np.ndarray = array_field(("N", "J"))
    flags: np.ndarray = array_field(("N",), dtype="<i8")
    sim_seconds: float = 0.0  # wall time the robot spent simulating, s


@message("ResetRequest", 2)
@dataclass
class ResetRequest:
    """Bring the robot to rest at `position` (default home). Replies with a JointState.
    Also restarts the teleop integrator there (keys.teleop_reset)."""

    seq: int
    stamp: float
    position: np.ndarray | None = array_field(("J",), optional=True)
    client: str = ""  # commander id (robot/reset is refused while another holds the lease)
    auth: str = ""  # shared.command_lease.sign(msg, lease token): proves the lease holder


@message("LeaseRequest", 1)
@dataclass
class LeaseRequest:
    """Claim (or, with the current `token`, renew) a robot's command lease for `client`
    (shared/command_lease.py). Replied with a LeaseGrant, or ErrorReply "busy"."""

    seq: int
    stamp: float
    client: str = ""  # the public commander label the states will show
    token: str = ""  # the current grant's token, to renew it; "" for a new claim


@message("LeaseGrant", 1)
@dataclass
class LeaseGrant:
    """The secret that binds the lease to its claimant: only the claimant sees this reply."""

    seq: int
    stamp: float
    client: str
    token: str  # sign every command and commanding request with it
    timeout_s: float = 1.0  # the lease lapses after this long without a command


@message("InfoRequest", 1)
@dataclass
class InfoRequest:
    seq: int = 0
    stamp: float = 0.0


@message("RobotInfo", 1)
@dataclass
class RobotInfo:
    """What a client needs to command a robot safely."""

    seq: int
    stamp: float
    robot_id: str
    model: str  # e.g. "baxter_left_arm"
    kind: str  # "emulator" or "bridge"
    joint_names: list[str]
    lower: np.ndarray = array_field(("J",))  # rad
    upper: np.ndarray = array_field(("J",))  # rad
    velocity_limit: np.ndarray = array_field(("J",))  # rad/s
    rate_hz: float = 100.0  # command/measurement rate
    fingerprint: str = ""  # ArmDescription.fingerprint() of the arm it drives
    modes: list[str] = field(default_factory=list)  # "realtime", "step", "trajectory"
    parameters: dict = field(default_factory=dict)  # model parameters, str -> number/str/list
    instance: str = ""  # the endpoint process's liveliness instance (keys.alive(...)): who
    # answers; "" from an endpoint that cannot prove it is announced


@message("TeleopInfo", 1)
@dataclass
class TeleopInfo:
    """What a teleop service's 100 Hz loop has done since it started: its ticks, the ticks it
    missed its deadline on, those it made up after a stall and those it skipped (a stall
    longer than it makes up: a gap in q_d), and how many setpoints had each status."""

    seq: int
    stamp: float
    instance: str
    source: str  # the input: "network" (keys.teleop_twist) or the local source's class name
    rate_hz: float = 100.0  # the loop's rate
    parameters: dict = field(default_factory=dict)  # str -> number: ticks, missed, skipped, ...


@message("ErrorReply", 1)
@dataclass
class ErrorReply:
    """Sent with `reply_err` when a request is refused. `code` is a short machine word."""

    seq: int
    stamp: float
    code: str  # "bad_request", "decode_error", "unknown_model", "busy", "internal",
    # "wrong_key" (a wildcard query on an exact-key endpoint), "time_budget" (stopped at it)
    message: str


# --- inference service ---------------------------------------------------------------------


@message("FilterRequest", 1)
@dataclass
class FilterRequest:
    """q_f = BRNN(q_d) over a whole trajectory (N >= T)."""

    seq: int
    stamp: float
    desired: np.ndarray = array_field(("N", "J"))
    model: str = "inverse"


@message("FeedforwardResponse", 1)
@dataclass
class FeedforwardResponse:
    seq: int
    stamp: float
    feedforward: np.ndarray = array_field(("N", "J"))  # q_f, rad
    error_history: list[float] = field(
        default_factory=list
    )  # ILC: model-predicted error per iteration
    seconds: float = 0.0
    model_fingerprint: str = ""
    stopped: str = ""  # "time_budget": the ILC ran out of time; feedforward is its best u
    # so far (len(error_history) - 1 iterations done). "" otherwise
    next_step: float = 1.0  # ILC: the line search's next trial step. An IlcRequest that
    # continues from `feedforward` with initial_step = next_step runs on exactly as if the
    # ILC had not been stopped (how a client chains time-budgeted requests)


@message("IlcRequest", 1)
@dataclass
class IlcRequest:
    """RNN + ILC: refine u from u0 (default q_d) on the forward model."""

    seq: int
    stamp: float
    desired: np.ndarray = array_field(("N", "J"))
    initial: np.ndarray | None = array_field(("N", "J"), optional=True)
    max_iterations: int = 50
    tolerance: float = 1e-4  # stop when the relative error decrease is below this
    request_id: str = ""  # progress is published on keys.ilc_progress(robot, request_id)
    initial_step: float = 1.0  # first trial step of the line search (a continuation passes
    # the previous reply's next_step)


@message("GradientRequest", 1)
@dataclass
class GradientRequest:
    """Model-based ILC direction for an error measured elsewhere (e.g. on the robot):
    the adjoint of the forward model at `command`, applied to `error` (N x J)."""

    seq: int
    stamp: float
    command: np.ndarray = array_field(("N", "J"))
    error: np.ndarray = array_field(("N", "J"))


@message("FitRequest", 1)
@dataclass
class FitRequest:
    """Do the loaded models still fit this robot? One tracked run: the command q_c the robot
    was sent (feedforward and feedback, whatever produced it) and the measured q, row t of
    `measured` one tick after row t of `command` (docs/protocol.md). Each model predicts the
    run (forward: q from q_c; inverse: q_c from q) and its error is compared with what it
    achieved on its own test set (services/inference/fit_check.py)."""

    seq: int
    stamp: float
    command: np.ndarray = array_field(("N", "J"))
    measured: np.ndarray = array_field(("N", "J"))
    models: list[str] = field(default_factory=list)  # model kinds to check; []: every loaded
    threshold: float = 0.0  # ratio above which a model no longer fits; 0: the service's


@message("FitReply", 1)
@dataclass
class FitReply:
    seq: int
    stamp: float
    # model -> {ratio, threshold, fits, statistic, worst_joint, joint, worst_ratio, speed,
    # allowance, mean_ratio, run_mse, promise_mse, samples, fingerprint}: ratio is the worst
    # joint's prediction MSE over its test set's, over the allowance for the run's speed
    # (statistic "worst-joint/allowance", fit_check.py); an entry without `statistic` came
    # from a service before it (ratio: the mean over joints), the coordinator reads it the
    # same way
    fits: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)  # model -> why it was not checked
    seconds: float = 0.0


@message("IlcProgress", 1)
@dataclass
class IlcProgress:
    seq: int
    stamp: float
    request_id: str
    iteration: int
    max_iterations: int
    error: float  # model-predicted l2 tracking error, rad


@message("StreamSample", 1)
@dataclass
class StreamSample:
    """One desired setpoint q_d(t) of a real-time stream (client -> inference)."""

    seq: int  # index t of the sample in the stream; a gap is a jump in seq
    stamp: float
    position: np.ndarray = array_field(("J",))
    end: bool = False  # last sample: flush the stream's tail
    reset: bool = False  # start a new stream at this sample
    model: str = "inverse"  # the streamable model kind that filters it (read when a stream
    # starts: a stream keeps its model to its end)


@message("FeedforwardSample", 1)
@dataclass
class FeedforwardSample:
    """q_f(t) for the stream sample with seq == index (inference -> client)."""

    seq: int
    stamp: float
    index: int
    feedforward: np.ndarray = array_field(("J",))
    latency_s: float = 0.0  # from the arrival of the newest needed q_d to publication


@message("ReloadRequest", 1)
@dataclass
class ReloadRequest:
    seq: int
    stamp: float
    models_dir: str = ""  # empty: reload from the directory the service started with


@message("ModelInfo", 1)
@dataclass
class ModelInfo:
    seq: int
    stamp: float
    models: dict = field(default_factory=dict)  # name -> {fingerprint, window, params, test_mse}
    # the service's request bounds: max_samples, max_ilc_iterations, max_ilc_work,
    # request_budget_s (a client sizes its requests by them instead of reading its config)
    limits: dict = field(default_factory=dict)
    kinds: list = field(default_factory=list)  # every model kind it knows: {name, role,
    # trainer, streamable, method, title, color, ...} (services/inference/kinds.py)


# --- teleop service ------------------------------------------------------------------------


@message("Twist", 2)
@dataclass
class Twist:
    """Commanded end-effector velocity v_d: angular (rad/s) then linear (m/s), in `frame`;
    or a joint jog (`joint_velocity`, the twist ignored), or a move toward home (`home`)."""

    seq: int
    stamp: float
    twist: np.ndarray = array_field((6,))
    deadman: bool = True
    frame: str = "base"  # "base" or "tool" (the tool frame of the current q_d)
    joint_velocity: np.ndarray | None = array_field(("J",), optional=True)  # rad/s: joint jog
    home: bool = False  # every joint toward the home pose, while held


@message("DesiredSetpoint", 2)
@dataclass
class DesiredSetpoint:
    """q_d(t) produced by the teleop QP at 100 Hz, with why velocity was zeroed, if it was,
    and how much of the commanded twist the arm can give (reach and limit warnings)."""

    seq: int
    stamp: float
    position: np.ndarray = array_field(("J",))
    joint_velocity: np.ndarray = array_field(("J",))
    status: str = "ok"  # "ok", "deadman_released", "input_lost", "infeasible", "solver_error"
    source: str = ""  # the teleop instance that published it (one q_d source per robot)
    commanded: np.ndarray | None = array_field((6,), optional=True)  # gated v_d, rad/s; m/s
    achieved: np.ndarray | None = array_field((6,), optional=True)  # J(q) qdot, same units
    at_limit: list[str] = field(default_factory=list)  # joints within the limit margin
