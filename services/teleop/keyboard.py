"""The terminal keyboard as a teleop input: key parsing, held keys, speed (no Zenoh).

A POSIX terminal sends bytes, not key presses and releases. What this module makes of them:

- **Keys as keys.** Arrow keys arrive as `ESC [ A` (or `ESC O A` in application mode),
  Page Up/Down as `ESC [ 5 ~` / `ESC [ 6 ~`; `parse_keys` turns them into key names
  ("up", "pageup", ...) instead of the letters they contain.
- **Hold to move (the deadman).** Every motion key moves the arm only while it is held;
  there is no separate deadman key. Without release events a held key is seen through the
  terminal's auto-repeat: the first press lasts `first_hold_s` (longer than the usual
  250-660 ms repeat delay), each repeat `repeat_hold_s` (a few repeat periods), so letting
  go stops the arm within `repeat_hold_s` and a single tap moves it for `first_hold_s`.
  Terminals that speak the kitty keyboard protocol (kitty, foot, WezTerm, Ghostty, recent
  Alacritty) report releases: the key then moves exactly as long as it is held.
- **Several keys at once.** Every held key adds its direction (w + a moves diagonally).
  Without release events a terminal repeats only the last key pressed, so two keys are
  held together only while you alternate them; with the kitty protocol, truly.
- **Speed.** `+` / `-` scale both speeds by `speed_step`; `--speed` sets the start.
  Space stops at once (forgets every held key); `q` or Ctrl-C quits.
- **Jog like MoveIt Servo.** `1`-`7` jog one joint (held), `n` flips the joint direction;
  `t` switches the motion keys between the base frame and the tool frame; `h` (held) moves
  every joint home; `x` switches step jog on (one press = one fixed step: 1 cm, 0.05 rad)
  and off; `[` / `]` shorten / lengthen the hold timing of terminals without releases.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from services.teleop.jog import JogSample

# key name -> (twist index, sign): [omega_x, omega_y, omega_z, v_x, v_y, v_z]
KEY_DIRECTIONS: dict[str, tuple[int, float]] = {
    "w": (3, 1.0), "s": (3, -1.0), "a": (4, 1.0), "d": (4, -1.0), "r": (5, 1.0), "f": (5, -1.0),
    "up": (3, 1.0), "down": (3, -1.0), "left": (4, 1.0), "right": (4, -1.0),
    "pageup": (5, 1.0), "pagedown": (5, -1.0),
    "i": (0, 1.0), "k": (0, -1.0), "j": (1, 1.0), "l": (1, -1.0), "u": (2, 1.0), "o": (2, -1.0),
}  # fmt: skip

KEY_MAP_TEXT = (
    ("w / s  or  Up / Down", "tool +x / -x (forward / back)"),
    ("a / d  or  Left / Right", "tool +y / -y (left / right)"),
    ("r / f  or  PgUp / PgDn", "tool +z / -z (up / down)"),
    ("i / k   j / l   u / o", "roll   pitch   yaw  (+ / -)"),
    ("1 ... 7,  n", "jog joint 1-7 (held); n flips the joint direction"),
    ("t", "motion keys in the base / tool frame"),
    ("h", "home: every joint toward the home pose (held)"),
    ("x", "step jog on / off: one press = one step (1 cm, 0.05 rad)"),
    ("+ / -   [ / ]", "speed up / down   hold timing shorter / longer"),
    ("space", "stop now"),
    ("q  or  Ctrl-C", "quit"),
)
"""What the screen shows, in the order it shows it."""
JOINT_KEYS = tuple("1234567")
HOLD_KEYS = (*KEY_DIRECTIONS, *JOINT_KEYS, "h")  # keys that move the arm while held
STEP_M, STEP_RAD = 0.01, 0.05  # one step of step jog: linear, angular / joint

_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}
_TILDE = {"5": "pageup", "6": "pagedown"}
# kitty keyboard protocol: CSI code[:alt...] [; mods[:event]] [; text] u, and the legacy
# forms CSI 1 ; mods:event A-D / CSI 5 ; mods:event ~ that it uses for arrows and paging
_KITTY_U = re.compile(rb"\x1b\[(\d+)(?::[\d:]*)?(?:;(\d+)(?::(\d))?)?(?:;[\d:]*)?u")
_CSI_ARROW = re.compile(rb"\x1b\[(?:1;(\d+)(?::(\d))?)?([ABCD])")
_CSI_TILDE = re.compile(rb"\x1b\[([56])(?:;(\d+)(?::(\d))?)?~")
_SS3_ARROW = re.compile(rb"\x1bO([ABCD])")
_KITTY_FLAGS = re.compile(rb"\x1b\[\?(\d+)u")  # reply to the CSI ? u support query
_CSI_ANY = re.compile(rb"\x1b\[[0-?]*[ -/]*[@-~]")  # any other complete CSI sequence
_EVENTS = {"1": "press", "2": "repeat", "3": "release"}
_KITTY_NAMES = {32: " ", 27: "escape", 13: "enter", 9: "tab", 127: "backspace"}


@dataclass(frozen=True)
class KeyEvent:
    name: str  # "w", "up", "pageup", " ", "+", "ctrl+c", "kitty" (protocol reply), ...
    kind: str = "press"  # "press", "repeat" or "release" (the last two: kitty only)


def _event(code: bytes | None) -> str:
    return _EVENTS.get(code.decode() if code else "1", "press")


def _ctrl(name: str, mods: bytes | None) -> str:
    """kitty modifiers are 1 + bitmask; bit 2 (value 4) is Ctrl."""
    return f"ctrl+{name}" if mods and (int(mods) - 1) & 4 else name


def parse_keys(buffer: bytes) -> tuple[list[KeyEvent], bytes]:
    """Key events in `buffer`, and the unparsed tail (an escape sequence cut in half by a
    read) to prepend to the next read. Unknown sequences are skipped whole."""
    events: list[KeyEvent] = []
    i = 0
    while i < len(buffer):
        if buffer[i] != 0x1B:
            ch = chr(buffer[i])
            events.append(KeyEvent("ctrl+c" if ch == "\x03" else ch))
            i += 1
            continue
        rest = buffer[i:]
        m, pattern = None, None
        for pattern in (_KITTY_FLAGS, _KITTY_U, _CSI_ARROW, _CSI_TILDE, _SS3_ARROW):
            if m := pattern.match(rest):
                break
        if m is None:
            if rest == b"\x1b" or rest == b"\x1bO" or re.fullmatch(rb"\x1b\[[0-?]*[ -/]*", rest):
                return events, rest  # a sequence cut by the read: the rest comes next
            other = _CSI_ANY.match(rest)
            if other:
                i += other.end()  # a sequence we do not use (focus, mouse, ...): skip it
            else:
                events.append(KeyEvent("escape"))  # ESC followed by a plain key
                i += 1
            continue
        if pattern is _KITTY_FLAGS:
            events.append(KeyEvent("kitty"))
        elif pattern is _KITTY_U:
            code = int(m.group(1))
            name = _KITTY_NAMES.get(code, chr(code) if code < 0x110000 else "?")
            events.append(KeyEvent(_ctrl(name, m.group(2)), _event(m.group(3))))
        elif pattern is _CSI_ARROW:
            events.append(KeyEvent(_ARROWS[m.group(3).decode()], _event(m.group(2))))
        elif pattern is _CSI_TILDE:
            events.append(KeyEvent(_TILDE[m.group(1).decode()], _event(m.group(3))))
        else:
            events.append(KeyEvent(_ARROWS[m.group(1).decode()]))
        i += m.end()
    return events, b""


@dataclass
class KeyboardState:
    """Held keys, speed and the twist they make; fed KeyEvents, testable without a tty."""

    linear_speed: float = 0.05  # m/s per held linear key
    angular_speed: float = 0.3  # rad/s per held angular key
    speed_step: float = 1.5  # factor of one + / - press
    max_linear_speed: float = 0.25  # m/s, the teleop's own clip (TeleopConfig)
    min_linear_speed: float = 0.005  # m/s
    first_hold_s: float = 0.6  # a first press lasts this long (longer than a repeat delay)
    repeat_hold_s: float = 0.15  # an auto-repeat keeps the key for this long (~4 periods)
    releases: bool = False  # the terminal reports key releases (kitty protocol)
    held: dict[str, float] = field(default_factory=dict)  # key -> held until, s
    quit: bool = False  # q or Ctrl-C was pressed
    joint_speed: float = 0.2  # rad/s of a joint jog (scales with + / -)
    joint_sign: float = 1.0  # n flips it
    frame: str = "base"  # t switches "base" / "tool"
    step: bool = False  # x: one press = one fixed step

    def press(self, key: str, now_s: float) -> None:
        """A plain key press (no release events): the auto-repeat path."""
        self.event(KeyEvent(key), now_s)

    def event(self, ev: KeyEvent, now_s: float) -> None:
        name = ev.name if ev.name in KEY_DIRECTIONS else ev.name.lower()
        if ev.name == "kitty":
            self.releases = True
        elif name in ("q", "ctrl+c"):
            self.quit = True
        elif name == " ":
            self.held.clear()
        elif name in ("+", "="):
            if ev.kind != "release":
                self.scale_speed(self.speed_step)
        elif name in ("-", "_"):
            if ev.kind != "release":
                self.scale_speed(1.0 / self.speed_step)
        elif name in ("n", "t", "x", "[", "]"):
            if ev.kind == "press":
                self.toggle(name)
        elif name in HOLD_KEYS:
            if self.step:
                if ev.kind == "press":  # repeats and releases do not move a step further
                    self.held[name] = now_s + self.step_s(name)
            elif ev.kind == "release":
                self.held.pop(name, None)
            elif self.releases:
                self.held[name] = now_s + 10 * self.first_hold_s  # until released (safety net)
            else:
                repeat = name in self.held and self.held[name] >= now_s
                self.held[name] = now_s + (self.repeat_hold_s if repeat else self.first_hold_s)

    def toggle(self, name: str) -> None:
        """n: joint direction, t: frame, x: step jog, [ / ]: hold timing x 0.8 / x 1.25."""
        if name == "n":
            self.joint_sign = -self.joint_sign
        elif name == "t":
            self.frame = "tool" if self.frame == "base" else "base"
        elif name == "x":
            self.step = not self.step
            self.held.clear()
        else:
            f = 0.8 if name == "[" else 1.25
            self.first_hold_s = float(np.clip(self.first_hold_s * f, 0.2, 2.0))
            self.repeat_hold_s = float(np.clip(self.repeat_hold_s * f, 0.05, 0.5))

    def step_s(self, key: str) -> float:
        """How long one step of `key` moves at the current speed, s."""
        if key in KEY_DIRECTIONS:
            index, _ = KEY_DIRECTIONS[key]
            return STEP_RAD / self.angular_speed if index < 3 else STEP_M / self.linear_speed
        return STEP_RAD / self.joint_speed

    def scale_speed(self, factor: float) -> None:
        """Scale both speeds, keeping the linear one within [min, max]."""
        new = float(np.clip(self.linear_speed * factor, self.min_linear_speed,
                            self.max_linear_speed))  # fmt: skip
        self.angular_speed *= new / self.linear_speed
        self.joint_speed *= new / self.linear_speed
        self.linear_speed = new

    def active(self, now_s: float) -> list[str]:
        """Keys held at now_s, in key-map order."""
        for key in [k for k, until in self.held.items() if until < now_s]:
            del self.held[key]
        return [k for k in HOLD_KEYS if k in self.held]

    def sample(self, now_s: float) -> JogSample:
        """Home beats a joint jog beats the motion keys (each held key adds its direction)."""
        twist, joints = np.zeros(6), np.zeros(len(JOINT_KEYS))
        keys = self.active(now_s)
        for key in keys:
            if key in KEY_DIRECTIONS:
                index, sign = KEY_DIRECTIONS[key]
                twist[index] += sign * (self.angular_speed if index < 3 else self.linear_speed)
            elif key in JOINT_KEYS:
                joints[JOINT_KEYS.index(key)] += self.joint_sign * self.joint_speed
        jog = None if not np.any(joints) else joints
        return JogSample(twist, bool(keys), now_s, jog, self.frame, "h" in keys, self.joint_speed)
