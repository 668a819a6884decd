"""The command lease: one commander per robot at a time (docs/protocol.md, point 7).

Part of the robot endpoint contract (shared/robot_endpoint.py), so the emulator and the
Robot Raconteur bridge hold the same rules (pure logic: no Zenoh, the clock is passed in):

- A client claims the lease on `keys.robot_lease` (`LeaseRequest` -> `LeaseGrant`): the
  robot hands it a secret token in the reply, which only the claimant sees. Every command
  and commanding request (step, trajectory, reset) it sends afterwards carries
  `auth = sign(msg, token)`, an HMAC of the whole message under the token; the label
  `client` stays public (it is in every `JointState.commander`), so knowing it is not
  enough: a command under the holder's label without a valid MAC is refused
  (`NotCommander`, FLAG_NOT_COMMANDER on the next state). A replayed message (one of the
  last `REPLAY_WINDOW` the grant accepted, byte for byte) is refused too.
- A token stays valid for its label until another client is granted the lease, so a holder
  back from a pause longer than the timeout takes the free lease again with its token.
- Unsigned commands (raw clients: tests, tools that never claimed) take only a free lease,
  as an *open* lease that nothing protects; a signed grant is never taken by them.
- The lease is tied to the holder's liveliness token `keys.alive(robot, "commander",
  client)`: when the token goes (the client closed its session, or died and the router
  dropped it) the lease is free at once.
- A holder that stops commanding without closing (paused, hung, or one that declared no
  token) loses the lease after `timeout_s` without a command; a request it has in flight
  (a real arm's slow reset move) never expires.

    lease = CommandLease(timeout_s=1.0)
    token = lease.grant("teleop-rec-12-ab", now=t)      # the reply to its LeaseRequest
    lease.claim("teleop-rec-12-ab", now=t, msg=sign(cmd, token))   # admitted (renewed)
    lease.claim("teleop-rec-12-ab", now=t, msg=cmd)     # unsigned: NotCommander
    lease.token_gone("teleop-rec-12-ab")                # its token went: the lease is free
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import hmac
import secrets
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.errors import FlextrackError
from shared.keys import check_id

COMMANDER_SERVICE = "commander"  # liveliness: keys.alive(robot, COMMANDER_SERVICE, client)
MAX_CLIENT_LEN = 64  # client ids travel in every command and state: keep them short
DEFAULT_LEASE_TIMEOUT_S = 1.0  # five watchdog timeouts: the arm is already holding still,
# and a client silent this long has stopped commanding
REPLAY_WINDOW = 16_384  # signed messages a grant remembers (160 s at 100 Hz): a replay of one
# of them is refused
AUTH_HEX = 32  # characters of the HMAC-SHA256 kept in `auth` (128 bits)


class NotCommander(FlextrackError, ValueError):
    """A command from a client that does not hold the lease; the message says who does."""

    def __init__(self, client: str, holder: str, why: str = ""):
        super().__init__(
            f"refused: client {client!r} does not hold the command lease "
            f"({holder!r} commands this robot; one commander at a time){why}"
        )
        self.client, self.holder = client, holder


def check_client(client: str) -> str:
    """The client id if it is usable, else ValueError saying what is wrong."""
    if not client:
        raise ValueError("command without a client id (JointCommand.client is empty)")
    if len(client) > MAX_CLIENT_LEN:
        raise ValueError(f"client id longer than {MAX_CLIENT_LEN} characters")
    return check_id(client, "client id")


def signing_bytes(msg: Any) -> bytes:
    """The canonical bytes a message's MAC covers: every field but `auth`, in field order
    (arrays as float64 with their shape, scalars by repr, exact for floats), so the MAC
    survives the codec's round trip."""
    parts = [type(msg).__name__.encode()]
    for f in dataclasses.fields(msg):
        if f.name == "auth":
            continue
        v = getattr(msg, f.name)
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v, dtype="<f8")
            parts.append(f"{f.name}:{a.shape}:".encode() + a.tobytes())
        else:
            parts.append(f"{f.name}:{v!r}".encode())
    return b"\x00".join(parts)


def mac(msg: Any, token: str) -> str:
    return hmac.new(token.encode(), signing_bytes(msg), hashlib.sha256).hexdigest()[:AUTH_HEX]


def sign(msg: Any, token: str) -> Any:
    """`msg` with `auth` set to its MAC under the lease token (a new message)."""
    return dataclasses.replace(msg, auth=mac(msg, token))


@dataclass
class _Grant:
    """A signed lease: who (public label), the secret, and the MACs seen under it."""

    client: str
    token: str
    seen: set[str] = field(default_factory=set)
    order: collections.deque[str] = field(default_factory=collections.deque)

    def verify(self, msg: Any) -> str:
        """ "" if `msg` is a fresh message signed with this grant's token, else why not. A
        message seen before (the same bytes again: a replay) is refused; an old seq with
        new content is the safety filter's to drop (FLAG_STALE_DROPPED)."""
        auth = str(msg.auth)
        if msg.client != self.client or not hmac.compare_digest(auth, mac(msg, self.token)):
            return "the message's lease signature is not the holder's (forged or revoked)"
        if auth in self.seen:
            return f"message seq {msg.seq} was already received (a replay)"
        self.seen.add(auth)
        self.order.append(auth)
        if len(self.order) > REPLAY_WINDOW:
            self.seen.discard(self.order.popleft())
        return ""


@dataclass
class CommandLease:
    """Who may command the robot now. Thread-safe; `now` is a monotonic clock in s."""

    timeout_s: float = DEFAULT_LEASE_TIMEOUT_S
    holder: str = ""  # "" when free
    _grant: _Grant | None = None  # the newest signed grant (valid until another is granted)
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

    @property
    def signed(self) -> bool:
        """The lease is held under a secret token (not an open lease)."""
        g = self._grant
        return bool(self.holder) and g is not None and g.client == self.holder

    def _refuse(self, client: str, why: str = "") -> NotCommander:
        self._refused = True
        self.refusals[client] = self.refusals.get(client, 0) + 1
        return NotCommander(client, self.holder, why)

    def grant(self, client: str, now: float, token: str = "") -> str:
        """A LeaseRequest: the secret token of a new (or, with the current `token`, renewed)
        lease for `client`; NotCommander while another holds it."""
        check_client(client)
        with self._lock:
            self._expire(now)
            g = self._grant
            renew = bool(token) and g is not None and hmac.compare_digest(token, g.token)
            if self.holder and not renew and not (self.holder == client and not self.signed):
                raise self._refuse(client)
            if not renew or g is None or g.client != client:
                g = self._grant = _Grant(client, secrets.token_hex(16))
            self.holder, self._last_s = client, now
            return g.token

    def claim(self, client: str, now: float, msg: Any = None) -> None:
        """Grant or renew the lease for `client`'s command `msg` (its `auth` checked against
        the grant's token); NotCommander if another holds it or the signature is wrong.
        ValueError for a malformed client id (the command is refused either way)."""
        check_client(client)
        auth = getattr(msg, "auth", "") if msg is not None else ""
        with self._lock:
            self._expire(now)
            if auth:
                g = self._grant
                why = "no lease was granted to it" if g is None else g.verify(msg)
                if why:
                    raise self._refuse(client, f": {why}")
                if self.holder and self.holder != client:
                    raise self._refuse(client)
            elif self.holder and (self.holder != client or self.signed):
                signed = self.holder == client and self.signed
                raise self._refuse(client, ": an unsigned command" if signed else "")
            elif not self.holder and self._grant is not None:
                self._grant = None  # an open lease: the last signed grant is revoked
            self.holder = client
            self._last_s = now

    def request(
        self, client: str, clock: Callable[[], float], msg: Any = None
    ) -> AbstractContextManager[None]:
        """Claim the lease now (NotCommander / ValueError at once) and hold it for the
        `with` block: it cannot lapse while the request runs; the block's end renews it."""
        self.claim(client, clock(), msg)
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

    def admit(self, client: str, now: float, msg: Any = None) -> tuple[bool, str]:
        """`claim` for streamed commands, which have no reply to refuse through: (admitted,
        why not). The reason is given once per refused client until a commander's token goes
        ("" after), so a refused stream is logged once, not at 100 Hz."""
        try:
            self.claim(client, now, msg)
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
