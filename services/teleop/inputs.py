"""Input sources for teleop: each `read(now_s)` returns the newest TwistSample or None.

- `ScriptSource`: a TwistScript played in real time from the first read (headless runs).
- `GamepadSource`: an Xbox-style gamepad through pygame's joystick module (the optional
  `[gamepad]` extra: `pip install -e '.[gamepad]'`). Mapping (SDL2 defaults on Linux, see
  `GamepadMapping`): hold LB (deadman), left stick -> v_x / v_y, triggers RT - LT -> v_z,
  right stick -> omega_x / omega_y, d-pad left/right -> omega_z. Releasing LB gives v_d = 0 at once.
- `KeyboardSource`: the terminal (POSIX tty, no window needed): arrow keys, several keys
  at once, speed keys, hold-to-move; the logic and the key map are in `keyboard.py`.
- `LatestTwist`: a thread-safe slot a Zenoh subscription on keys.teleop_twist writes into.

A source never invents motion: no sample, a stale sample or a released deadman all reach
`controller.gate_twist`, which turns them into v_d = 0 with the reason.
"""

from __future__ import annotations

import os
import re
import select
import sys
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.teleop.controller import TwistSample
from services.teleop.jog import JogSample
from services.teleop.keyboard import KEY_DIRECTIONS, KeyboardState, parse_keys
from shared.errors import FlextrackError
from shared.teleop_script import TwistScript

__all__ = ["KEY_DIRECTIONS", "GamepadSource", "InputSource", "KeyboardSource", "KeyboardState"]


class InputSource(Protocol):
    def read(self, now_s: float) -> TwistSample | None:
        """Newest sample at time now_s (time.monotonic() s), or None if there is none."""
        ...

    def close(self) -> None: ...


class InputUnavailable(FlextrackError, RuntimeError):
    """An input device or its library is missing; the message says what to install/plug."""


# --- subscription slot ------------------------------------------------------------------------
class LatestTwist:
    """Newest Twist from the network, stamped with its arrival time (monotonic s)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sample: TwistSample | None = None
        self.received = 0

    def put(
        self, twist: np.ndarray, deadman: bool, arrival_s: float | None = None,
        joints: np.ndarray | None = None, frame: str = "base", home: bool = False,
    ) -> None:  # fmt: skip
        sample = JogSample(
            np.array(twist, dtype=float), bool(deadman),
            time.monotonic() if arrival_s is None else arrival_s,
            None if joints is None else np.array(joints, dtype=float), frame, bool(home),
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
                "the gamepad input needs pygame, the project's [gamepad] extra: "
                "`.venv/bin/pip install -e '.[gamepad]'` (or use --script FILE / --keyboard)"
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


# --- keyboard (key parsing and held-key logic: services/teleop/keyboard.py) ------------------
class KeyboardSource:
    """Reads keys from this process's terminal in cbreak mode (POSIX only). Asks the
    terminal for the kitty keyboard protocol (key releases: true hold-to-move) and falls
    back to auto-repeat timing where it is not spoken."""

    def __init__(self, state: KeyboardState | None = None, probe_s: float = 0.2):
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
        self._tail = b""
        self._kitty = False
        self._probe_kitty(probe_s)

    def _write(self, data: bytes) -> None:
        out = sys.stdout
        if out.isatty():
            out.buffer.write(data) if hasattr(out, "buffer") else out.write(data.decode())
            out.flush()

    def _probe_kitty(self, timeout_s: float) -> None:
        """`CSI ? u` is answered only by kitty-protocol terminals; `CSI c` (device
        attributes) by every terminal, so its reply ends the wait early."""
        self._write(b"\x1b[?u\x1b[c")
        deadline = time.monotonic() + timeout_s
        data = b""
        while time.monotonic() < deadline and not data.rstrip().endswith(b"c"):
            if select.select([self._fd], [], [], max(0.0, deadline - time.monotonic()))[0]:
                data += os.read(self._fd, 256)
        if b"\x1b[?" in data and re.search(rb"\x1b\[\?\d+u", data):
            self._write(b"\x1b[>11u")  # disambiguate + event types + all keys as escapes
            self._kitty = True
            self.state.releases = True
        self._tail = re.sub(rb"\x1b\[\?[\d;]*[uc]", b"", data)  # keys typed meanwhile

    @property
    def releases(self) -> bool:
        return self._kitty

    @property
    def quit_requested(self) -> bool:
        return self.state.quit

    def read(self, now_s: float) -> TwistSample | None:
        data = self._tail
        while select.select([self._fd], [], [], 0)[0]:
            chunk = os.read(self._fd, 1024)
            if not chunk:
                break
            data += chunk
        events, self._tail = parse_keys(data)
        for ev in events:
            self.state.event(ev, now_s)
        return self.state.sample(now_s)

    def close(self) -> None:
        if self._kitty:
            self._write(b"\x1b[<u")  # pop our keyboard mode
        self._termios.tcsetattr(self._fd, self._termios.TCSADRAIN, self._saved)
