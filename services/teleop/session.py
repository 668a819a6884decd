"""One q_d source per robot, and the three ways a teleop process runs (Zenoh adapters).

Before it publishes anything a teleop process looks for another teleop service announced
for the same robot (liveliness `flextrack/<robot>/alive/teleop/*`):

- nobody: it **drives**: runs the QP and publishes q_d (DesiredSetpoint.source = its
  instance id), announcing itself as the robot's teleop service. If two start at the same
  moment, the one with the larger instance id withdraws (refuses, one line).
- another one runs and this process reads a local device (keyboard, gamepad): it becomes
  that service's **input**: it publishes the device's twists on `teleop/twist`, which the
  running service (e.g. the one `flextrack up` starts) turns into q_d. If the running
  service takes no network twists (it plays a script or reads its own device), it refuses
  in one line.
- another one runs and this process has no local device (network twists or a script): it
  **stands by**, says so, and starts driving when the other one stops.

One input per teleop service, too: two keyboards feeding one service would interleave
their twists (one held key, the other's "no key" every few ticks). Twists carry no sender,
so an input listens on `teleop/twist` for twists it did not send (`OtherInputs`): seen
before it starts, or in its own first second (two started together), it refuses in one
line; seen later, the screen warns.

The live screen (`screen.py`) shows which of these it is doing.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from services.teleop.inputs import InputSource
from services.teleop.jog import JogSample
from services.teleop.screen import Monitor, MonitorLogHandler, render
from shared import keys
from shared.codec import encode
from shared.errors import FlextrackError
from shared.messages import DesiredSetpoint, JointState, Twist, now
from shared.periodic import run_periodic
from shared.transport import Node, discover

log = logging.getLogger("flextrack.teleop")
MATCH_WAIT_S = 1.5  # how long an input waits to see the running service subscribe
LISTEN_S = 0.5  # an input listens this long for another input before it sends: 50 ticks
WITHDRAW_S = 1.0  # another input seen within this much of our start: we came second


class TeleopRefused(FlextrackError, RuntimeError):
    """This process must not publish for the robot; the message says why and what to do."""


def other_teleops(node: Node, timeout: float = 1.0) -> list[str]:
    """Instance ids of the other teleop services announced for this node's robot."""
    found = discover(node.session, "teleop", node.robot, timeout=timeout)
    return sorted(s.instance for s in found if s.instance != node.instance)


def check_alone_after_announce(node: Node) -> None:
    """Two that started together both see nobody, then both announce: the larger instance
    id withdraws, so exactly one publishes."""
    rivals = [r for r in other_teleops(node, timeout=0.5) if r < node.instance]
    if rivals:
        raise TeleopRefused(
            f"teleop service {rivals[0]} started at the same moment and publishes q_d for "
            f"robot {node.robot!r}; this one ({node.instance}) withdraws"
        )


def stand_by(node: Node, others: list[str], poll_s: float = 0.5) -> bool:
    """Wait while another teleop service publishes for the robot; True once it is gone,
    False if this process was told to stop meanwhile."""
    msg = (
        f"standing by: teleop service {', '.join(others)} already publishes q_d for robot "
        f"{node.robot!r}; this one starts publishing when it stops (Ctrl-C to quit)"
    )
    log.warning(msg)
    while not node.stopping:
        if not other_teleops(node, timeout=poll_s):
            log.info("the other teleop service stopped: taking over")
            return True
        time.sleep(poll_s)
    return False


def watch_robot(node: Node, monitor: Monitor) -> None:
    """Feed the screen with the robot's state (commander lease, fallback flags)."""
    node.subscribe(
        keys.robot_state(node.robot), JointState,
        lambda msg, _k: monitor.robot_state(msg, time.monotonic()), dims={"J": 7},
    )  # fmt: skip


class OtherInputs:
    """Counts twists on the robot's teleop/twist that this process did not send (pure: fed
    the stamps we sent and the stamps seen; a stamp survives the codec exactly)."""

    def __init__(self, memory: int = 4096) -> None:
        self._lock = threading.Lock()
        self._mine: collections.deque[float] = collections.deque(maxlen=memory)
        self._mine_set: set[float] = set()
        self.seen = 0  # foreign twists so far
        self.first_s: float | None = None  # when the first one arrived (monotonic s)

    def sent(self, stamp: float) -> None:
        with self._lock:
            if len(self._mine) == self._mine.maxlen:
                self._mine_set.discard(self._mine[0])
            self._mine.append(stamp)
            self._mine_set.add(stamp)

    def received(self, stamp: float, now_s: float) -> bool:
        """True (and counted) if this twist is not one of ours."""
        with self._lock:
            if stamp in self._mine_set:
                return False
            self.seen += 1
            if self.first_s is None:
                self.first_s = now_s
            return True


def _refuse_second_input(service: str, robot: str) -> TeleopRefused:
    return TeleopRefused(
        f"teleop service {service} of robot {robot!r} already gets twists from another "
        "input (a keyboard, gamepad or script player): one input at a time; quit that one "
        "first"
    )


def _connect_input(node: Node, service: str):
    """The twist publisher, once the running `service` subscribes to it, and the count of
    other inputs' twists (after LISTEN_S of listening: none yet). TeleopRefused if it never
    subscribes (it takes no network twists) or another input already feeds it."""
    pub = node.publisher(keys.teleop_twist(node.robot))
    others = OtherInputs()
    node.subscribe(
        keys.teleop_twist(node.robot), Twist,
        lambda msg, _k: others.received(msg.stamp, time.monotonic()), dims=None,
    )  # fmt: skip
    deadline = time.monotonic() + MATCH_WAIT_S
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
    if not pub.matching_status.matching:
        raise TeleopRefused(
            f"robot {node.robot!r} already has teleop service {service}, and it takes no "
            "network twists (it plays a script or reads its own device): stop it first, or "
            "drive that one"
        )
    time.sleep(LISTEN_S)
    if others.seen:
        raise _refuse_second_input(service, node.robot)
    return pub, others


def _watch_service(node: Node, service: str, monitor: Monitor | None) -> threading.Event:
    """An event set when `service` leaves; the screen fed with its q_d and the robot's
    state (with a monitor)."""
    gone = threading.Event()

    def on_teleop(inst, present: bool) -> None:
        if inst.instance == service and not present:
            gone.set()

    node.watch("teleop", on_change=on_teleop)
    if monitor is not None:
        node.subscribe(
            keys.teleop_desired(node.robot), DesiredSetpoint,
            lambda msg, _k: monitor.setpoint(msg, time.monotonic())
            if msg.source == service else None, dims={"J": 7},
        )  # fmt: skip
        watch_robot(node, monitor)
    return gone


def _input_tick(
    node: Node, pub, others: OtherInputs, source: InputSource, service: str,
    gone: threading.Event,
) -> Callable[[int, float], bool]:  # fmt: skip
    """One tick of an input: the device's twist published (a second input that started
    with this one makes this one yield; a later one is warned about once); True to end."""
    started = time.monotonic()
    warned = False

    def tick(index: int, now_s: float) -> bool:
        nonlocal warned
        if others.seen and others.first_s is not None:
            if others.first_s - started < WITHDRAW_S:  # started together: this one yields
                raise _refuse_second_input(service, node.robot)
            if not warned:
                warned = True
                log.warning("another input also sends twists to teleop service %s", service)
        sample = source.read(now_s)
        if sample is not None:
            jog = {"frame": sample.frame, "joint_velocity": sample.joints, "home": sample.home}
            msg = Twist(seq=index + 1, stamp=now(), twist=np.asarray(sample.twist, float),
                        deadman=bool(sample.deadman),
                        **(jog if isinstance(sample, JogSample) else {}))  # fmt: skip
            others.sent(msg.stamp)
            pub.put(encode(msg))
        return bool(getattr(source, "quit_requested", False)) or gone.is_set()

    return tick


def run_as_input(
    node: Node, source: InputSource, service: str, monitor: Monitor | None, rate_hz: float,
    duration_s: float | None = None,
) -> int:  # fmt: skip
    """Publish the local device's twists to the running teleop `service` at rate_hz until
    quit, stop, or that service leaves. TeleopRefused if it takes no network twists or
    another input already feeds it."""
    pub, others = _connect_input(node, service)
    gone = _watch_service(node, service, monitor)
    log.info("input for teleop service %s: twists -> %s", service, keys.teleop_twist(node.robot))
    tick = _input_tick(node, pub, others, source, service, gone)
    run_periodic(tick, 1.0 / rate_hz, lambda: node.stopping, duration_s, record_work=False)
    if gone.is_set():
        log.warning("teleop service %s stopped: nothing left to drive", service)
        return 1
    return 0


@contextlib.contextmanager
def live_screen(node: Node, monitor: Monitor | None, endpoint: str) -> Iterator[None]:
    """The rich live screen while the block runs (nothing without a monitor). Log lines
    go to the screen's last lines meanwhile, so they do not tear the display."""
    if monitor is None:
        yield
        return
    from rich.console import Console
    from rich.live import Live

    monitor.router = endpoint
    root = logging.getLogger()
    saved = root.handlers[:]
    root.handlers = [MonitorLogHandler(monitor)]

    def frame():
        try:
            monitor.router_ok = bool(node.session.info.routers_zid())
        except Exception:  # a closed session: the router is gone for us
            monitor.router_ok = False
        return render(monitor.snapshot(time.monotonic()))

    console = Console(file=sys.stdout)
    try:
        with Live(get_renderable=frame, console=console, refresh_per_second=4, transient=False):
            yield
    finally:
        root.handlers = saved
        for line in monitor.log:
            print(line, file=sys.stderr)


def on_publish_to(monitor: Monitor | None) -> Callable[[DesiredSetpoint], None] | None:
    if monitor is None:
        return None
    return lambda msg: monitor.setpoint(msg, time.monotonic())
