"""Input sources for teleop: each `read(now_s)` returns the newest TwistSample or None.

- `ScriptSource`: a TwistScript played in real time from the first read (headless runs).
- `GamepadSource`: an Xbox-style gamepad through pygame's joystick module (optional
  dependency: `pip install pygame`). Mapping (SDL2 defaults on Linux, see `GamepadMapping`):
  hold LB (deadman), left stick -> v_x / v_y, triggers RT - LT -> v_z, right stick ->
  omega_x / omega_y, d-pad left/right -> omega_z. Releasing LB gives v_d = 0 at once.
- `KeyboardSource`: terminal fallback (POSIX tty, no window needed). A terminal reports key
  presses but not releases, so the key auto-repeat is the deadman: the twist of the last key
  lasts `hold_s` (longer than the usual 250-500 ms auto-repeat delay) and space stops at once.
  Keys: w/s +-x, a/d +-y, r/f +-z (linear); i/k, j/l, u/o +-x, +-y, +-z (angular).
- `LatestTwist`: a thread-safe slot a Zenoh subscription on keys.teleop_twist writes into.

A source never invents motion: no sample, a stale sample or a released deadman all reach
`controller.gate_twist`, which turns them into v_d = 0 with the reason.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.teleop.controller import TwistSample
from shared.teleop_script import TwistScript


class InputSource(Protocol):
    def read(self, now_s: float) -> TwistSample | None:
        """Newest sample at time now_s (time.monotonic() s), or None if there is none."""
        ...

    def close(self) -> None: ...


class InputUnavailable(RuntimeError):
    """An input device or its library is missing; the message says what to install/plug."""


# --- subscription slot ------------------------------------------------------------------------
class LatestTwist:
    """Newest Twist from the network, stamped with its arrival time (monotonic s)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sample: TwistSample | None = None
        self.received = 0

    def put(self, twist: np.ndarray, deadman: bool, arrival_s: float | None = None) -> None:
        sample = TwistSample(
            np.array(twist, dtype=float), bool(deadman),
            time.monotonic() if arrival_s is None else arrival_s,
        )  # fmt: skip
        with self._lock:
            self._sample = sample
            self.received += 1

    def read(self, now_s: float) -> TwistSample | None:
        with self._lock:
            return self._sample

    def close(self) -> None:
        pass


# --- scripted --------------------------------------------------------------------------------
class ScriptSource:
    """Plays a script in real time; t = 0 is the first `read`. None once the script ends."""

    def __init__(self, script: TwistScript):
        self.script = script
        self.t0: float | None = None

    def elapsed(self, now_s: float) -> float:
        if self.t0 is None:
            self.t0 = now_s
        return now_s - self.t0

    def finished(self, now_s: float) -> bool:
        return self.t0 is not None and now_s - self.t0 > self.script.duration_s

    def read(self, now_s: float) -> TwistSample | None:
        s = self.script.sample_at(self.elapsed(now_s))
        return None if s is None else TwistSample(s[0], s[1], now_s)

    def close(self) -> None:
        pass


# --- gamepad ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class GamepadMapping:
    """Which axis/button drives what. Defaults: an Xbox pad under SDL2 on Linux."""

    deadman_button: int = 4  # LB: must be held for any motion
    linear_x_axis: int = 1  # left stick up/down (up is negative in SDL, hence the sign)
    linear_x_sign: float = -1.0
    linear_y_axis: int = 0  # left stick left/right (left = +y, the base frame's left)
    linear_y_sign: float = -1.0
    up_trigger_axis: int = 5  # RT raises the tool
    down_trigger_axis: int = 2  # LT lowers it
    angular_x_axis: int = 3  # right stick left/right -> roll
    angular_y_axis: int = 4  # right stick up/down -> pitch
    angular_y_sign: float = -1.0
    hat: int = 0  # d-pad left/right -> yaw
    deadzone: float = 0.12  # stick noise around centre that must not move the arm
    linear_speed: float = 0.10  # m/s at full stick
    angular_speed: float = 0.5  # rad/s at full stick
    triggers_rest_at_minus_one: bool = True  # SDL reports released triggers as -1


def _dead(value: float, deadzone: float) -> float:
    """Deadzone with rescaling so output is continuous and reaches +-1 at full deflection."""
    if abs(value) <= deadzone:
        return 0.0
    return float(np.sign(value) * (abs(value) - deadzone) / (1.0 - deadzone))


def gamepad_twist(
    axes: list[float], buttons: list[bool], hats: list[tuple[int, int]], mapping: GamepadMapping
) -> tuple[np.ndarray, bool]:
    """Pure mapping of one gamepad reading to (twist [omega rad/s; v m/s], deadman)."""

    def axis(i: int) -> float:
        return float(axes[i]) if 0 <= i < len(axes) else 0.0

    def trigger(i: int) -> float:
        a = axis(i) if 0 <= i < len(axes) else (-1.0 if mapping.triggers_rest_at_minus_one else 0.0)
        return (a + 1.0) / 2.0 if mapping.triggers_rest_at_minus_one else max(a, 0.0)

    m = mapping
    deadman = 0 <= m.deadman_button < len(buttons) and bool(buttons[m.deadman_button])
    hat_x = hats[m.hat][0] if 0 <= m.hat < len(hats) else 0
    lin = np.array([
        m.linear_x_sign * _dead(axis(m.linear_x_axis), m.deadzone),
        m.linear_y_sign * _dead(axis(m.linear_y_axis), m.deadzone),
        _dead(trigger(m.up_trigger_axis) - trigger(m.down_trigger_axis), m.deadzone),
    ])  # fmt: skip
    ang = np.array([
        _dead(axis(m.angular_x_axis), m.deadzone),
        m.angular_y_sign * _dead(axis(m.angular_y_axis), m.deadzone),
        -float(hat_x),
    ])  # fmt: skip
    twist = np.concatenate([m.angular_speed * ang, m.linear_speed * lin])
    if not deadman:
        twist[:] = 0.0
    return twist, deadman


class GamepadSource:
    """The first (or `index`-th) joystick seen by pygame/SDL2; polls it on every read."""

    def __init__(self, mapping: GamepadMapping | None = None, index: int = 0):
        try:
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # no window: headless event pump
            os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
            import pygame
        except ImportError as exc:
            raise InputUnavailable(
                "the gamepad input needs pygame: `.venv/bin/pip install pygame` "
                "(or use --script FILE / --keyboard)"
            ) from exc
        self._pg = pygame
        pygame.display.init()
        pygame.joystick.init()
        count = pygame.joystick.get_count()
        if index >= count:
            raise InputUnavailable(f"no gamepad at index {index}: pygame sees {count} joystick(s)")
        self.joystick = pygame.joystick.Joystick(index)
        self.joystick.init()
        self.mapping = mapping or GamepadMapping()
        self.name = self.joystick.get_name()

    def read(self, now_s: float) -> TwistSample | None:
        self._pg.event.pump()  # SDL updates joystick state only while events are pumped
        js = self.joystick
        axes = [js.get_axis(i) for i in range(js.get_numaxes())]
        buttons = [bool(js.get_button(i)) for i in range(js.get_numbuttons())]
        hats = [js.get_hat(i) for i in range(js.get_numhats())]
        twist, deadman = gamepad_twist(axes, buttons, hats, self.mapping)
        return TwistSample(twist, deadman, now_s)

    def close(self) -> None:
        self._pg.joystick.quit()
        self._pg.display.quit()


# --- keyboard --------------------------------------------------------------------------------
KEY_DIRECTIONS: dict[str, tuple[int, float]] = {
    "w": (3, 1.0), "s": (3, -1.0), "a": (4, 1.0), "d": (4, -1.0), "r": (5, 1.0), "f": (5, -1.0),
    "i": (0, 1.0), "k": (0, -1.0), "j": (1, 1.0), "l": (1, -1.0), "u": (2, 1.0), "o": (2, -1.0),
}  # fmt: skip
"""key -> (twist index, sign): linear x/y/z on w-s, a-d, r-f; angular on i-k, j-l, u-o."""


@dataclass
class KeyboardState:
    """Pure keyboard logic, fed one key at a time; testable without a terminal."""

    linear_speed: float = 0.05  # m/s per held key
    angular_speed: float = 0.3  # rad/s per held key
    hold_s: float = 0.6  # a key's twist lasts this long after its last (auto-repeated) press
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    last_key_s: float | None = None

    def press(self, key: str, now_s: float) -> None:
        if key == " ":
            self.twist = np.zeros(6)
            self.last_key_s = None
            return
        hit = KEY_DIRECTIONS.get(key.lower())
        if hit is None:
            return
        index, sign = hit
        self.twist = np.zeros(6)
        self.twist[index] = sign * (self.angular_speed if index < 3 else self.linear_speed)
        self.last_key_s = now_s

    def sample(self, now_s: float) -> TwistSample:
        held = self.last_key_s is not None and now_s - self.last_key_s <= self.hold_s
        return TwistSample(self.twist.copy() if held else np.zeros(6), held, now_s)


class KeyboardSource:
    """Reads keys from this process's terminal in cbreak mode (POSIX only)."""

    def __init__(self, state: KeyboardState | None = None):
        if not sys.stdin.isatty():
            raise InputUnavailable("the keyboard input needs an interactive terminal on stdin")
        try:
            import termios
            import tty
        except ImportError as exc:
            raise InputUnavailable("the keyboard input needs a POSIX terminal (termios)") from exc
        self._termios = termios
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        self.state = state or KeyboardState()

    def read(self, now_s: float) -> TwistSample | None:
        while select.select([self._fd], [], [], 0)[0]:
            key = os.read(self._fd, 1).decode(errors="ignore")
            if key:
                self.state.press(key, now_s)
        return self.state.sample(now_s)

    def close(self) -> None:
        self._termios.tcsetattr(self._fd, self._termios.TCSADRAIN, self._saved)
