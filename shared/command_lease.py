"""The command lease: one commander per robot at a time (docs/protocol.md, point 7).

Part of the robot endpoint contract, so the emulator and the Robot Raconteur bridge hold
the same rules (pure logic: no Zenoh, the clock is passed in):

- A command or a commanding request (step, trajectory, reset) names its `client`. When
  nobody holds the lease, the first such client gets it; while it holds it, everyone
  else's commands are refused (`NotCommander`, `FLAG_NOT_COMMANDER` on the next state).
- The lease is tied to the holder's liveliness token `keys.alive(robot, "commander",
  client)`: when the token goes (the client closed its session, or died and the router
  dropped it) the lease is free at once.
- A holder that stops commanding without closing (paused, hung, or one that declared no
  token) loses the lease after `timeout_s` without a command; a request it has in flight
  (a real arm's slow reset move) never expires.

    lease = CommandLease(timeout_s=1.0)
    lease.claim("teleop-rec-12-ab", now=t)       # granted (or renewed)
    lease.claim("check-robot-13-cd", now=t)      # raises NotCommander naming the holder
    lease.token_gone("teleop-rec-12-ab")         # its token went: the lease is free
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field

from shared.keys import check_id

COMMANDER_SERVICE = "commander"  # liveliness: keys.alive(robot, COMMANDER_SERVICE, client)
MAX_CLIENT_LEN = 64  # client ids travel in every command and state: keep them short
DEFAULT_LEASE_TIMEOUT_S = 1.0  # five watchdog timeouts: the arm is already holding still,
# and a client silent this long has stopped commanding


class NotCommander(ValueError):
    """A command from a client that does not hold the lease; the message says who does."""

    def __init__(self, client: str, holder: str):
        super().__init__(
            f"refused: client {client!r} does not hold the command lease "
            f"({holder!r} commands this robot; one commander at a time)"
        )
        self.client, self.holder = client, holder


def check_client(client: str) -> str:
    """The client id if it is usable, else ValueError saying what is wrong."""
    if not client:
        raise ValueError("command without a client id (JointCommand.client is empty)")
    if len(client) > MAX_CLIENT_LEN:
        raise ValueError(f"client id longer than {MAX_CLIENT_LEN} characters")
    return check_id(client, "client id")


@dataclass
class CommandLease:
    """Who may command the robot now. Thread-safe; `now` is a monotonic clock in s."""

    timeout_s: float = DEFAULT_LEASE_TIMEOUT_S
    holder: str = ""  # "" when free
    _last_s: float = 0.0  # holder's last command, s
    _in_flight: dict[str, int] = field(default_factory=dict)  # client -> requests running
    _refused: bool = False  # a refusal since the last state (FLAG_NOT_COMMANDER)
    refusals: dict[str, int] = field(default_factory=dict)  # client -> commands refused
    _reported: set[str] = field(default_factory=set)  # refused clients `admit` reported
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def _expire(self, now: float) -> None:
        busy = self._in_flight.get(self.holder, 0) > 0
        if self.holder and not busy and now - self._last_s > self.timeout_s:
            self.holder = ""

    def claim(self, client: str, now: float) -> None:
        """Grant or renew the lease for `client`; NotCommander if another holds it.
        ValueError for a malformed client id (the command is refused either way)."""
        check_client(client)
        with self._lock:
            self._expire(now)
            if self.holder and self.holder != client:
                self._refused = True
                self.refusals[client] = self.refusals.get(client, 0) + 1
                raise NotCommander(client, self.holder)
            self.holder = client
            self._last_s = now

    def request(self, client: str, clock: Callable[[], float]) -> AbstractContextManager[None]:
        """Claim the lease now (NotCommander / ValueError at once) and hold it for the
        `with` block: it cannot lapse while the request runs; the block's end renews it."""
        self.claim(client, clock())
        with self._lock:
            self._in_flight[client] = self._in_flight.get(client, 0) + 1
        return self._held(client, clock)

    @contextmanager
    def _held(self, client: str, clock: Callable[[], float]) -> Iterator[None]:
        try:
            yield
        finally:
            with self._lock:
                left = self._in_flight.pop(client, 1) - 1
                if left > 0:
                    self._in_flight[client] = left
                if self.holder == client:
                    self._last_s = clock()

    def current(self, now: float) -> str:
        """The holder at time `now` ("" when free)."""
        with self._lock:
            self._expire(now)
            return self.holder

    def admit(self, client: str, now: float) -> tuple[bool, str]:
        """`claim` for streamed commands, which have no reply to refuse through: (admitted,
        why not). The reason is given once per refused client until a commander's token goes
        ("" after), so a refused stream is logged once, not at 100 Hz."""
        try:
            self.claim(client, now)
            return True, ""
        except ValueError as exc:  # NotCommander included: flagged on the next state
            with self._lock:
                first = client not in self._reported
                self._reported.add(client)
            return False, str(exc) if first else ""

    def token_gone(self, client: str) -> None:
        """A commander's liveliness token went: if it held the lease, the lease is free."""
        with self._lock:
            self._reported.clear()
            if self.holder == client:
                self.holder = ""

    def take_refused(self) -> bool:
        """True once after one or more refusals (the next JointState's FLAG_NOT_COMMANDER)."""
        with self._lock:
            refused, self._refused = self._refused, False
            return refused
