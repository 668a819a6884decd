"""Desired joint trajectories: the paper's training set, the unseen test set, and user files.

    >>> arm = load_arm()
    >>> spec = TrainingSetSpec(n_random=100, n_sinusoid=400, seed=0)   # the paper's 500
    >>> items = spec.items()                          # [TrajectoryItem(id, kind, seed), ...]
    >>> q_d = generate(items[0], arm, spec.params)    # (2500, 7) rad at 100 Hz
    >>> q_test = test_sinusoid(arm)                   # not in any training set
    >>> q_user = load_trajectory("my_traj.csv", arm)  # validated, columns mapped by joint name

Two families as in the paper's data collection, and a third of the motions the studies and
teleoperation have but neither of those does:
- "random": band-limited noise (random Fourier coefficients up to a random cutoff), so the
  motion is smooth and rich in frequencies but never white noise a flexible joint cannot follow;
- "sinusoid": a few sines per joint with random amplitudes, frequencies and phases;
- "segments": holds, slow moves, constant-velocity moves, reversals and corners (issue 23): a
  joint-space polyline through random waypoints, 0.5-4 s per segment, some segments holds,
  some moving only a few joints (a single teleop key), corners rounded over 0.05-0.5 s.
Each is `centre + envelope(t) * shape(t)`: the envelope is a quintic smoothstep ramp (zero
value, velocity and acceleration at both ends), so every trajectory starts and ends at rest at
its centre pose. The shape is then scaled down per joint (never clipped, which would create
kinks) until it stays `margin` inside the position limits and under `velocity_fraction` of the
velocity limits. All randomness comes from `numpy.random.default_rng(seed)`: the same
(kind, seed, params) always gives the same array.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.errors import FlextrackError
from shared.robot_description import ArmDescription

KINDS = ("random", "sinusoid", "segments")
# Test trajectories use seeds in their own range; training seeds are capped below it.
TEST_SEED_BASE = 1 << 40
MAX_SET_SEED = 1_000_000
_SEEDS_PER_SET = 100_000


class TrajectoryError(FlextrackError, ValueError):
    """A trajectory (usually a user file) is malformed or unsafe for the arm."""


@dataclass(frozen=True)
class GeneratorParams:
    """Shape of the generated trajectories; recorded in every dataset's meta.json."""

    n_samples: int = 2500  # setpoints per trajectory (paper: 2500 = 25 s)
    rate_hz: float = 100.0  # setpoint rate (the robot's control rate)
    margin: float = 0.1  # rad kept clear of each position limit (emulator clamps at the limit)
    velocity_fraction: float = 0.8  # of the URDF velocity limit, headroom for the joint's lag
    hold_s: float = 0.3  # s at rest before and after the motion: the arm settles at the end
    ramp_s: float = 2.0  # s of smoothstep envelope ramp, so the motion starts/ends at rest
    centre_spread: float = 0.5  # rad, centre pose = home + U(-spread, spread) per joint
    sin_amplitude: tuple[float, float] = (0.05, 0.7)  # rad per sine; covers the test's 0.3-0.6
    sin_frequency: tuple[float, float] = (0.05, 0.5)  # Hz; covers the test's 0.1-0.3
    sin_components: int = 2  # up to this many sines per joint: varying magnitude/frequency
    random_amplitude: tuple[float, float] = (0.1, 0.7)  # rad, peak deviation per joint
    random_cutoff: tuple[float, float] = (0.1, 0.8)  # Hz, band limit of the random family
    segment_s: tuple[float, float] = (0.5, 4.0)  # s per segment of the segments family
    segment_amplitude: tuple[float, float] = (0.1, 0.7)  # rad, waypoint spread per joint
    segment_hold: float = 0.25  # share of segments that hold still
    segment_corner_s: tuple[float, float] = (0.05, 0.5)  # s over which corners are rounded

    def __post_init__(self) -> None:
        if self.n_samples < 2 * round((self.hold_s + self.ramp_s) * self.rate_hz) + 10:
            raise ValueError(
                f"n_samples={self.n_samples} is too short for hold_s={self.hold_s} and "
                f"ramp_s={self.ramp_s} at {self.rate_hz} Hz at both ends"
            )
        if not 0 < self.velocity_fraction <= 1:
            raise ValueError(f"velocity_fraction must be in (0, 1], got {self.velocity_fraction}")


@dataclass(frozen=True)
class TrajectoryItem:
    """One trajectory of a set: enough to regenerate it exactly."""

    id: str  # unique in a dataset, also its file name: e.g. "sinusoid-0042"
    kind: str  # "random" or "sinusoid"
    seed: int  # numpy default_rng seed


@dataclass(frozen=True)
class TrainingSetSpec:
    """A reproducible training set: `n_random` + `n_sinusoid` trajectories from `seed`."""

    n_random: int = 100  # paper's purely random trajectories
    n_sinusoid: int = 400  # paper's multi-joint sinusoids
    seed: int = 0  # set seed; trajectory i gets seed * 100000 + i
    params: GeneratorParams = field(default_factory=GeneratorParams)
    n_segments: int = 0  # holds, ramps, reversals, corners (the "segments" family)

    def __post_init__(self) -> None:
        if not 0 <= self.seed < MAX_SET_SEED:
            raise ValueError(f"set seed must be in [0, {MAX_SET_SEED}), got {self.seed}")
        if min(self.n_random, self.n_sinusoid, self.n_segments) < 0:
            raise ValueError("trajectory counts must be >= 0")
        if self.n_random + self.n_sinusoid + self.n_segments > _SEEDS_PER_SET:
            raise ValueError(f"at most {_SEEDS_PER_SET} trajectories per set")

    def items(self) -> list[TrajectoryItem]:
        base = self.seed * _SEEDS_PER_SET
        out = [TrajectoryItem(f"random-{i:04d}", "random", base + i) for i in range(self.n_random)]
        out += [
            TrajectoryItem(f"sinusoid-{i:04d}", "sinusoid", base + self.n_random + i)
            for i in range(self.n_sinusoid)
        ]
        first = base + self.n_random + self.n_sinusoid  # after the paper's: their seeds unchanged
        out += [
            TrajectoryItem(f"segments-{i:04d}", "segments", first + i)
            for i in range(self.n_segments)
        ]
        return out


def envelope(params: GeneratorParams) -> np.ndarray:
    """(N,) in [0, 1]: rest, quintic smoothstep up, 1, smoothstep down, rest."""
    n = params.n_samples
    hold = round(params.hold_s * params.rate_hz)
    ramp = round(params.ramp_s * params.rate_hz)
    s = np.linspace(0.0, 1.0, ramp)
    up = s**3 * (10 - 15 * s + 6 * s**2)  # zero 1st and 2nd derivative at both ends
    w = np.ones(n)
    w[:hold] = 0.0
    w[hold : hold + ramp] = up
    w[n - hold - ramp : n - hold] = up[::-1]
    w[n - hold :] = 0.0
    return w


def _time(params: GeneratorParams) -> np.ndarray:
    return np.arange(params.n_samples) / params.rate_hz


def _centre(arm: ArmDescription, rng: np.random.Generator, p: GeneratorParams) -> np.ndarray:
    c = arm.home + rng.uniform(-p.centre_spread, p.centre_spread, arm.dof)
    return np.clip(c, arm.lower + p.margin, arm.upper - p.margin)


def _sinusoid_shape(rng: np.random.Generator, p: GeneratorParams, dof: int) -> np.ndarray:
    t = _time(p)
    shape = np.zeros((p.n_samples, dof))
    for j in range(dof):
        for _ in range(rng.integers(1, p.sin_components + 1)):
            a = rng.uniform(*p.sin_amplitude)
            f = rng.uniform(*p.sin_frequency)
            shape[:, j] += a * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return shape


def _random_shape(rng: np.random.Generator, p: GeneratorParams, dof: int) -> np.ndarray:
    n = p.n_samples
    freqs = np.fft.rfftfreq(n, 1.0 / p.rate_hz)
    shape = np.zeros((n, dof))
    for j in range(dof):
        cutoff = rng.uniform(*p.random_cutoff)
        band = (freqs > 0) & (freqs <= cutoff)
        coef = np.zeros(len(freqs), complex)
        coef[band] = rng.normal(size=band.sum()) + 1j * rng.normal(size=band.sum())
        x = np.fft.irfft(coef, n)
        peak = np.max(np.abs(x))
        shape[:, j] = x / peak * rng.uniform(*p.random_amplitude) if peak > 0 else 0.0
    return shape


def _segments_shape(rng: np.random.Generator, p: GeneratorParams, dof: int) -> np.ndarray:
    """A polyline through random waypoints (holds, few-joint moves) with rounded corners."""
    n = p.n_samples
    knots_t, knots_q = [0.0], [np.zeros(dof)]
    while knots_t[-1] < n / p.rate_hz:
        q = knots_q[-1].copy()
        if rng.random() >= p.segment_hold:
            moving = rng.random(dof) < rng.uniform(0.2, 1.0)  # some segments move few joints
            spread = rng.uniform(*p.segment_amplitude, dof)
            q[moving] = rng.uniform(-spread, spread)[moving]
        knots_t.append(knots_t[-1] + rng.uniform(*p.segment_s))
        knots_q.append(q)
    t = _time(p)
    kq = np.array(knots_q)
    shape = np.stack([np.interp(t, knots_t, kq[:, j]) for j in range(dof)], axis=1)
    width = max(1, round(rng.uniform(*p.segment_corner_s) * p.rate_hz))
    box = np.ones(width) / width
    for _ in range(2):  # two box passes: corners with continuous velocity
        padded = np.concatenate(
            [np.repeat(shape[:1], width, 0), shape, np.repeat(shape[-1:], width, 0)]
        )
        shape = np.stack(
            [np.convolve(padded[:, j], box, mode="same")[width:-width] for j in range(dof)], 1
        )
    return shape


def _fit_to_limits(
    centre: np.ndarray, shape: np.ndarray, arm: ArmDescription, p: GeneratorParams
) -> np.ndarray:
    """centre + envelope * shape, each joint's shape scaled down to respect the limits."""
    dev = envelope(p)[:, None] * shape
    lo, hi = arm.lower + p.margin - centre, arm.upper - p.margin - centre  # lo <= 0 <= hi
    with np.errstate(divide="ignore", invalid="ignore"):
        k_hi = np.where(dev.max(0) > 0, hi / dev.max(0), np.inf)
        k_lo = np.where(dev.min(0) < 0, lo / dev.min(0), np.inf)
        vmax = np.max(np.abs(np.diff(dev, axis=0)), axis=0) * p.rate_hz
        k_v = np.where(vmax > 0, p.velocity_fraction * arm.velocity_limit / vmax, np.inf)
    k = np.minimum(1.0, np.minimum(np.minimum(k_hi, k_lo), k_v))
    return centre + dev * k


def generate(item: TrajectoryItem, arm: ArmDescription, params: GeneratorParams) -> np.ndarray:
    """The desired trajectory q_d (n_samples, dof) in rad of one set item."""
    if item.kind not in KINDS:
        raise ValueError(f"trajectory kind must be one of {KINDS}, got {item.kind!r}")
    rng = np.random.default_rng(item.seed)
    centre = _centre(arm, rng, params)
    make = {"random": _random_shape, "sinusoid": _sinusoid_shape, "segments": _segments_shape}[
        item.kind
    ]
    return _fit_to_limits(centre, make(rng, params, arm.dof), arm, params)


def test_sinusoid(arm: ArmDescription, params: GeneratorParams | None = None) -> np.ndarray:
    """The unseen test sinusoid (paper's first test trajectory): one sine per joint around
    `arm.home`, amplitudes 0.3-0.6 rad, frequencies 0.1-0.3 Hz, from a seed no training set
    uses. (n_samples, dof) rad."""
    p = params or GeneratorParams()
    rng = np.random.default_rng(TEST_SEED_BASE)
    a = rng.uniform(0.3, 0.6, arm.dof)
    f = rng.uniform(0.1, 0.3, arm.dof)
    phase = rng.uniform(0, 2 * np.pi, arm.dof)
    shape = a * np.sin(2 * np.pi * f * _time(p)[:, None] + phase)
    return _fit_to_limits(
        np.clip(arm.home, arm.lower + p.margin, arm.upper - p.margin), shape, arm, p
    )


def test_random(arm: ArmDescription, params: GeneratorParams | None = None) -> np.ndarray:
    """The unseen random (band-limited) test trajectory, from a seed no training set uses."""
    p = params or GeneratorParams()
    return generate(TrajectoryItem("test-random", "random", TEST_SEED_BASE + 1), arm, p)


# Not pytest tests, despite the names the experiments use: keep pytest from collecting them
# in test modules that import them.
test_sinusoid.__test__ = False  # type: ignore[attr-defined]
test_random.__test__ = False  # type: ignore[attr-defined]


# ---------------------------------------------------------------- user files


def load_trajectory(
    path: str | Path, arm: ArmDescription, rate_hz: float = 100.0, min_samples: int = 100
) -> np.ndarray:
    """Read and validate a user trajectory: `.npy` (N x dof, columns in `arm.joint_names`
    order) or `.csv` with a header row naming every joint once (any column order).

    Returns (N, dof) rad in `arm.joint_names` order. Raises TrajectoryError saying what was
    wrong and what is valid: shape, non-numeric or NaN/inf values, positions outside the
    limits, a step faster than the velocity limit at `rate_hz`, fewer than `min_samples`."""
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"trajectory file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            q = np.load(path, allow_pickle=False)
        except Exception as e:
            raise TrajectoryError(f"{path}: not a readable .npy array ({e})") from e
    elif suffix == ".csv":
        q = _read_csv(path, arm)
    else:
        raise TrajectoryError(
            f"{path}: expected a .npy or .csv file, got {suffix or 'no suffix'!r}"
        )
    return validate_trajectory(q, arm, rate_hz, min_samples, source=str(path))


def _read_csv(path: Path, arm: ArmDescription) -> np.ndarray:
    names = list(arm.joint_names)
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise TrajectoryError(f"{path}: empty file; expected a header row with {names}")
    header = [h.strip() for h in rows[0]]
    unknown = [h for h in header if h not in names]
    missing = [n for n in names if n not in header]
    dupes = sorted({h for h in header if header.count(h) > 1})
    if unknown or missing or dupes:
        raise TrajectoryError(
            f"{path}: bad CSV header {header}: "
            + "; ".join(
                msg
                for msg in (
                    f"unknown columns {unknown}" if unknown else "",
                    f"missing joints {missing}" if missing else "",
                    f"duplicate columns {dupes}" if dupes else "",
                )
                if msg
            )
            + f". The header must name each of {names} exactly once (any order)"
        )
    order = [header.index(n) for n in names]
    data = []
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise TrajectoryError(
                f"{path}:{line}: {len(row)} values, expected {len(header)} (one per column)"
            )
        try:
            values = [float(c) for c in row]
        except ValueError as e:
            raise TrajectoryError(f"{path}:{line}: non-numeric value ({e})") from e
        data.append([values[i] for i in order])
    return np.array(data, dtype=float).reshape(-1, len(names))


def validate_trajectory(
    q: np.ndarray,
    arm: ArmDescription,
    rate_hz: float = 100.0,
    min_samples: int = 100,
    source: str = "trajectory",
) -> np.ndarray:
    """Check shape, finiteness, position and velocity limits; returns a float copy."""
    q = np.asarray(q)
    if q.ndim != 2 or q.shape[1] != arm.dof:
        raise TrajectoryError(
            f"{source}: expected an N x {arm.dof} array (columns {arm.joint_names}), "
            f"got shape {q.shape}"
        )
    if not np.issubdtype(q.dtype, np.number):
        raise TrajectoryError(f"{source}: expected numbers, got dtype {q.dtype}")
    q = q.astype(float)
    if len(q) < min_samples:
        raise TrajectoryError(
            f"{source}: {len(q)} samples is too short; need at least {min_samples} "
            f"({min_samples / rate_hz:.1f} s at {rate_hz:g} Hz)"
        )
    bad = ~np.isfinite(q)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise TrajectoryError(f"{source}: NaN/inf at sample {i}, joint {arm.joint_names[j]}")
    for j, name in enumerate(arm.joint_names):
        out = (q[:, j] < arm.lower[j]) | (q[:, j] > arm.upper[j])
        if out.any():
            i = int(np.argmax(out))
            raise TrajectoryError(
                f"{source}: joint {name} = {q[i, j]:.4f} rad at sample {i} is outside its "
                f"limits [{arm.lower[j]:.4f}, {arm.upper[j]:.4f}] rad"
            )
    if len(q) > 1:
        v = np.abs(np.diff(q, axis=0)) * rate_hz
        for j, name in enumerate(arm.joint_names):
            if v[:, j].max() > arm.velocity_limit[j]:
                i = int(np.argmax(v[:, j]))
                raise TrajectoryError(
                    f"{source}: joint {name} moves at {v[i, j]:.3f} rad/s between samples "
                    f"{i} and {i + 1} (at {rate_hz:g} Hz); its velocity limit is "
                    f"{arm.velocity_limit[j]:.3f} rad/s"
                )
    return q


def save_csv(path: str | Path, q: np.ndarray, arm: ArmDescription) -> Path:
    """Write a trajectory in the CSV format `load_trajectory` reads (header = joint names)."""
    path = Path(path)
    q = validate_trajectory(q, arm, min_samples=1)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(arm.joint_names)
        w.writerows([[f"{v:.9g}" for v in row] for row in q])
    return path
