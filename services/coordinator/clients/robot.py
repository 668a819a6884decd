"""Client side of the robot endpoint contract (docs/protocol.md), for the emulator or a bridge:
the Zenoh implementation of `shared.robot.Robot`.

    with RobotClient(session, "baxter") as robot:
        info = robot.info()
        robot.reset(info_home)                    # rest at a pose
        state = robot.step(q_c)                   # lockstep: state one tick later
        resp = robot.run_trajectory(q_c_array)    # lockstep: the whole response at once

Every call validates replies against the arm's joint count and raises RemoteError when the
robot refuses a request (the robot's ErrorReply message is in the exception). Commands
carry this client's id (`client`) for the robot's command lease, and the first one
declares the liveliness token that ends the lease when the client closes or dies and
claims the lease on robot/lease: the robot's reply holds a secret token, and every command
and commanding request is signed with it (shared/command_lease.py), so nobody who merely
reads the id in the robot's states can command under it. A robot commanded by someone
else refuses with code "busy" (`CommandRefused` at the claim); a faulted robot refuses
with code "fault", raised as `shared.robot.RobotFaulted` (one line with the robot's reason).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import zenoh

from shared import keys
from shared.codec import encode
from shared.command_lease import sign
from shared.errors import FlextrackError
from shared.messages import (
    FeedforwardCommand,
    FeedforwardFilter,
    InfoRequest,
    JointCommand,
    JointState,
    LeaseGrant,
    LeaseRequest,
    ResetRequest,
    RobotInfo,
    TrajectoryRequest,
    TrajectoryResponse,
    now,
)
from shared.robot import ImplausibleEndpoint, RobotFaulted, lag_contradiction
from shared.robot_description import ArmDescription, load_arm
from shared.transport import (
    Node,
    NoReply,
    RemoteError,
    declare_commander,
    discover,
    new_client_id,
    request,
)

log = logging.getLogger("flextrack.robot")
CLAIM_WAIT_S = 1.5  # a lease held by a client that just stopped lapses within 1 s


class RobotMismatch(FlextrackError, RuntimeError):
    """The endpoint drives a different arm than this build was made for."""


class CommandRefused(FlextrackError, RuntimeError):
    """The robot's command lease is held by another client: our commands do not count."""


# What a robot endpoint's info must carry to say who it is. "instance" joins once RobotInfo
# has it (the robot endpoint core, issue 24): a field the message has must not be empty.
IDENTITY_FIELDS = ("fingerprint", "instance")


def endpoint_identity_problem(info: RobotInfo, arm: ArmDescription) -> str | None:
    """Why a robot endpoint may not be driven or recorded from (None: it may): its info
    lacks an identity field, or it drives another arm than the local description."""
    has = {f.name for f in dataclasses.fields(info)}
    missing = [f for f in IDENTITY_FIELDS if f in has and not getattr(info, f)]
    if missing:
        return (
            f"its info carries no {' or '.join(missing)}: refusing an endpoint that does not "
            "say which arm it drives (an old or a fake endpoint?)"
        )
    if tuple(info.joint_names) != tuple(arm.joint_names) or info.fingerprint != arm.fingerprint():
        return (
            f"drives {info.model} {info.joint_names} (fingerprint {info.fingerprint}); this "
            f"build expects {arm.joint_names} (fingerprint {arm.fingerprint()})"
        )
    return None


class Lease:
    """This client's side of a robot's command lease: the liveliness token that frees it
    when we go, and the secret token the robot granted, to sign every commanding message."""

    def __init__(self, session: zenoh.Session, robot: str, client: str, timeout: float = 10.0):
        self.session, self.robot, self.client, self.timeout = session, robot, client, timeout
        self._alive: Any = None
        self.token = ""  # "" until granted (or from an endpoint without robot/lease)

    def claim(self, wait_s: float = CLAIM_WAIT_S) -> str:
        """Declare the liveliness token and claim (or renew) the lease; CommandRefused if
        another client keeps it for `wait_s`. Returns the client id."""
        if self._alive is None:
            self._alive = declare_commander(self.session, self.robot, self.client)
        deadline = time.monotonic() + wait_s
        while True:
            req = LeaseRequest(seq=0, stamp=now(), client=self.client, token=self.token)
            try:
                grant = request(self.session, keys.robot_lease(self.robot), req, LeaseGrant,
                                self.timeout)  # fmt: skip
            except RemoteError as exc:
                if exc.code != "busy" or time.monotonic() > deadline:
                    raise CommandRefused(f"robot {self.robot!r}: {exc.message}") from exc
                time.sleep(0.1)
                continue
            except NoReply:  # an endpoint that predates robot/lease: unsigned commands
                log.warning("robot %r grants no lease (robot/lease): commands unsigned", self.robot)
                return self.client
            self.token = grant.token
            return self.client

    def sign(self, msg: Any) -> Any:
        """`msg` signed with the lease token (unchanged if none was granted)."""
        return sign(msg, self.token) if self.token else msg

    def close(self) -> None:
        if self._alive is not None:
            self._alive.undeclare()
            self._alive = None


@dataclass
class RobotClient:
    """Talks to one robot id (a `shared.robot.Robot`). Thread-safe for one caller at a time
    per method."""

    session: zenoh.Session
    robot: str
    timeout: float = 10.0  # s, for single-tick requests
    trajectory_timeout: float = 600.0  # s, a whole 2500-tick trajectory on a slow host
    # s, a reset: in real time the arm moves there (the emulator: up to ~8 s of path plus
    # 3 s of settling, and it waits twice that on a host that skips ticks; the bridge: the
    # arm's own move, 15 s at most), so 10 s timed out after a long drive (issue 27)
    reset_timeout: float = 30.0
    name: str = "flextrack"  # readable part of the commander id the robot shows

    def __post_init__(self) -> None:
        self._seq = itertools.count(1)  # next() is atomic: safe from several threads
        self._info: RobotInfo | None = None
        self._publisher: zenoh.Publisher | None = None
        self._ff_publisher: zenoh.Publisher | None = None
        self.client = new_client_id(self.name)  # commander id (JointState.commander)
        self.lease = Lease(self.session, self.robot, self.client, self.timeout)
        self._claimed = False

    def commander_id(self, wait_s: float = CLAIM_WAIT_S) -> str:
        """Declare our commander token and claim the lease before the first command
        (CommandRefused if another client keeps it for `wait_s`); returns the client id."""
        if not self._claimed:
            self.lease.claim(wait_s)
            self._claimed = True
            self._publishers()  # declared before any clock starts: a first sample is late
        return self.client

    def _publishers(self) -> tuple[zenoh.Publisher, zenoh.Publisher]:
        """The real-time command and feedforward publishers (declared once)."""
        if self._publisher is None:
            self._publisher = self.session.declare_publisher(
                keys.robot_command(self.robot),
                priority=zenoh.Priority.REAL_TIME,
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        if self._ff_publisher is None:
            self._ff_publisher = self.session.declare_publisher(
                keys.robot_feedforward(self.robot), priority=zenoh.Priority.REAL_TIME,
                express=True,
            )  # fmt: skip
        return self._publisher, self._ff_publisher

    def _ask(self, key: str, msg: Any, cls: type, timeout: float, **kw: Any) -> Any:
        """A commanding request, signed; after a "busy" refusal (our lease lapsed and was
        taken, or our token revoked) the lease is claimed again once and the request resent."""
        self.commander_id()
        try:
            return request(self.session, key, self.lease.sign(msg), cls, timeout, self.dims, **kw)
        except RemoteError as exc:
            if exc.code == "fault":
                raise RobotFaulted.from_refusal(self.robot, exc.message) from exc
            if exc.code != "busy" or self.lease.token == "":
                raise
        self.lease.claim()  # CommandRefused if another client holds it now
        msg.seq = self._next_seq()
        try:
            return request(self.session, key, self.lease.sign(msg), cls, timeout, self.dims, **kw)
        except RemoteError as exc:
            if exc.code == "fault":
                raise RobotFaulted.from_refusal(self.robot, exc.message) from exc
            raise

    def fault(self) -> str:
        """Why the robot says it is faulted now (robot/info parameters["fault"]; "" when it
        is not), or why its info could not be read: for the one line a client stops with."""
        try:
            return str(self.info(refresh=True).parameters.get("fault", ""))
        except FlextrackError as exc:
            return f"robot/info: {exc}"

    def _next_seq(self) -> int:
        return next(self._seq)

    @property
    def dims(self) -> dict[str, int]:
        return {"J": len(self.info().joint_names)}

    def info(self, refresh: bool = False) -> RobotInfo:
        if self._info is None or refresh:
            self._info = request(
                self.session,
                keys.robot_info(self.robot),
                InfoRequest(seq=self._next_seq(), stamp=now()),
                RobotInfo,
                self.timeout,
            )
        return self._info

    def check_arm(self) -> RobotInfo:
        """Refuse to drive an endpoint whose arm differs from the local robot description,
        or whose info does not say which arm it drives and which instance it is."""
        info = self.info()
        problem = endpoint_identity_problem(info, load_arm())
        if problem:
            raise RobotMismatch(f"robot {self.robot!r}: {problem}")
        return info

    def set_feedforward_filter(self, spec: FeedforwardFilter) -> RobotInfo:
        """Give the robot the linear filter it plays when our learned q_f is late (feedforward
        mode); RemoteError if it refuses it. Raises NoReply from an endpoint without it."""
        spec = replace(spec, seq=self._next_seq(), stamp=now(), client=self.commander_id())
        return self._ask(keys.robot_feedforward_filter(self.robot), spec, RobotInfo, self.timeout)

    def reset(self, position: np.ndarray | None = None) -> JointState:
        msg = ResetRequest(
            seq=self._next_seq(),
            stamp=now(),
            position=None if position is None else np.asarray(position, float),
            client=self.commander_id(),
        )
        return self._ask(keys.robot_reset(self.robot), msg, JointState, self.reset_timeout)

    def step(self, command: np.ndarray) -> JointState:
        """Lockstep: apply one setpoint, get the state one 100 Hz tick later."""
        msg = JointCommand(
            seq=self._next_seq(), stamp=now(), position=np.asarray(command, float),
            client=self.commander_id(),
        )  # fmt: skip
        return self._ask(keys.robot_step(self.robot), msg, JointState, self.timeout, realtime=True)

    def run_trajectory(
        self, command: np.ndarray, start: np.ndarray | None = None, reset: bool = True
    ) -> TrajectoryResponse:
        """Lockstep trajectory: row i of the reply is the state one tick after command row i."""
        msg = TrajectoryRequest(
            seq=self._next_seq(),
            stamp=now(),
            command=np.asarray(command, float),
            start=None if start is None else np.asarray(start, float),
            reset=reset,
            client=self.commander_id(),
        )
        resp = self._ask(
            keys.robot_trajectory(self.robot), msg, TrajectoryResponse, self.trajectory_timeout
        )
        contradiction = lag_contradiction(resp.applied, resp.position)
        if contradiction:
            raise ImplausibleEndpoint(
                f"robot {self.robot!r}: its trajectory reply contradicts its info "
                f"({contradiction}): refusing its data (a fake endpoint under this id?)"
            )
        return resp

    def send_command(self, command: np.ndarray, fallback: bool = False) -> int:
        """Real-time mode: publish one setpoint; returns its sequence number. `fallback`:
        computed without feedforward (the robot flags it, FLAG_FEEDFORWARD_LATE)."""
        client = self.commander_id()
        seq = self._next_seq()
        msg = JointCommand(
            seq=seq, stamp=now(), position=np.asarray(command, float), client=client,
            fallback=fallback,
        )  # fmt: skip
        self._publishers()[0].put(encode(self.lease.sign(msg)))
        return seq

    def send_feedforward(
        self,
        index: int,
        desired: np.ndarray,
        feedforward: np.ndarray | None = None,
        gain: float = 0.0,
        delay: int = 0,
        source: str = "",
    ) -> int:
        """Feedforward command mode (shared/feedforward_mode.py): reference sample `index`,
        q_d(n) and, once known, q_f(n) (None: later); the robot plays it at its own tick.
        `source`: the teleop instance whose StopCommands hold the stream ("" for a replay or
        a study: no stop holds it); signed with the rest. Returns the message's seq."""
        client = self.commander_id()
        seq = self._next_seq()
        msg = FeedforwardCommand(
            seq=seq, stamp=now(), index=int(index), desired=np.asarray(desired, float),
            feedforward=None if feedforward is None else np.asarray(feedforward, float),
            gain=float(gain), delay=int(delay), client=client, source=source,
        )  # fmt: skip
        self._publishers()[1].put(encode(self.lease.sign(msg)))
        return seq

    def close(self) -> None:
        """Undeclare the publishers and the commander token: the robot frees our lease."""
        for pub in (self._publisher, self._ff_publisher):
            if pub is not None:
                pub.undeclare()
        self._publisher = self._ff_publisher = None
        self.lease.close()
        self._claimed = False

    def __enter__(self) -> RobotClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def robot_ids(session: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """Robot ids with a live emulator or bridge, in stable order."""
    found = discover(session, "robot_emulator", timeout=timeout) + discover(
        session, "rr_bridge", timeout=timeout
    )
    return sorted({s.robot for s in found})


@contextmanager
def coordinator_node(ctx_obj, name: str = "coordinator") -> Iterator[Node]:
    """A client session for coordinator commands (no liveliness token: it serves nothing)."""
    node = Node(ctx_obj.settings, robot=ctx_obj.robot, service=name)
    try:
        yield node
    finally:
        node.close()
