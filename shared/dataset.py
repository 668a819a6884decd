"""The training-data store: written by the coordinator (`flextrack collect`), read by the trainer.

    ds = Dataset.create("runs/data/train", RobotRecord.from_arm(arm), rate_hz=100.0,
                        generator={"n_samples": 2500, ...}, items=[TrajectoryRecord(...), ...])
    for tid in ds.missing():                   # resume: only what is not on disk yet
        ds.write(tid, q_d=..., q=..., applied=...)
    data = Dataset.open("runs/data/train").load_arrays()   # [TrajectoryData, ...]
    ds.fingerprint()                           # stored in checkpoints trained on it

Layout (one self-describing directory):

    meta.json                 format/version, robot (model, joint names, limits, arm
                              fingerprint), rate, generator parameters and seeds, and the planned
                              trajectories (id, kind, seed) in order
    trajectories/<id>.npz     q_d, q, applied (N x J, float64 rad), flags (N,), one per trajectory

Why a directory of .npz files and not one HDF5 file: collection appends a trajectory every few
seconds from several worker threads and must survive Ctrl-C or a crash at any instant. Each
trajectory is written to a temporary file and `os.replace`d into place, which is atomic on
POSIX: a trajectory is either wholly on disk or absent, never half-written, and "what is left to
do" is just the planned ids without a file. A single HDF5 file offers none of that (an
interrupted append can corrupt the whole file, and h5py writers must be serialised), and the
trainer loads everything into memory anyway. meta.json is written once, atomically, at creation.

Row convention: q[i] is the joint position measured one tick (1 / rate_hz s) after command q_d[i]
was sent; `applied[i]` is what the robot actually applied after its safety clamps. The robot
rested at q_d[0] before row 0.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from shared.errors import FlextrackError
from shared.robot_description import ArmDescription

DATASET_FORMAT = "flextrack-dataset"
DATASET_VERSION = 1
_ARRAYS = ("q_d", "q", "applied")


class DatasetError(FlextrackError, RuntimeError):
    """A dataset directory is missing, damaged, or does not match what the caller expects."""


class DiskFull(FlextrackError, OSError):
    """Too little free space for the work or the file about to be written."""


FREE_SPACE_MARGIN = 64 * 1024 * 1024  # left free beyond what a write needs: logs, the OS


def ensure_free_space(path: Path, need_bytes: int, what: str) -> None:
    """Refuse, in one line, to start `what` when the filesystem holding `path` (or its
    nearest existing parent) has less than `need_bytes` + a margin free: a full disk is found
    before the work, not by the save at its end."""
    where = Path(path).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    if free < need_bytes + FREE_SPACE_MARGIN:
        raise DiskFull(
            f"{what}: {free / 1e6:.0f} MB free on the filesystem of {where}, need "
            f"{(need_bytes + FREE_SPACE_MARGIN) / 1e6:.0f} MB; free some space first"
        )


def clean_temporaries(directory: Path, pattern: str = "*.tmp") -> int:
    """Remove the temporaries (`pattern`) that atomic_write leaves in `directory` when its
    process is killed mid-write; returns how many. Call it where nobody else is writing the
    same files (a dataset at collect start, a checkpoint before it is saved again)."""
    stale = list(Path(directory).glob(pattern)) if Path(directory).is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


@dataclass(frozen=True)
class RobotRecord:
    """The robot the data came from, so a model can be traced and checked against its arm."""

    robot_model: str  # e.g. "baxter_left_arm"
    joint_names: tuple[str, ...]  # column order of every array
    lower: tuple[float, ...]  # rad
    upper: tuple[float, ...]  # rad
    velocity_limit: tuple[float, ...]  # rad/s
    arm_fingerprint: str  # ArmDescription.fingerprint(): checkpoints compare it

    @staticmethod
    def from_arm(arm: ArmDescription) -> RobotRecord:
        return RobotRecord(
            arm.robot_model,
            tuple(arm.joint_names),
            tuple(float(v) for v in arm.lower),
            tuple(float(v) for v in arm.upper),
            tuple(float(v) for v in arm.velocity_limit),
            arm.fingerprint(),
        )


@dataclass(frozen=True)
class TrajectoryRecord:
    """One planned trajectory: its file id and how it was generated."""

    id: str  # file name stem, unique in the dataset
    kind: str  # generator family ("random", "sinusoid", "file", ...)
    seed: int  # generator seed (-1 when not generated)


@dataclass(frozen=True)
class TrajectoryData:
    """One collected trajectory, arrays N x J in rad (see the module's row convention)."""

    id: str
    kind: str
    q_d: np.ndarray  # commanded (desired) positions
    q: np.ndarray  # measured positions, row i one tick after command row i
    applied: np.ndarray  # commands actually applied after the robot's safety clamps
    flags: np.ndarray  # (N,) robot safety flags per tick (0 = untouched)


def atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Write `path` so readers see the old file or the whole new one, never a part:
    `write(f)` fills a temporary file beside it (binary), which is fsynced and renamed over
    `path`. Used for every file one process writes and another reads (datasets,
    checkpoints, saved studies)."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o644)  # mkstemp makes 0600; other users/containers read these files
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class Dataset:
    """A dataset directory (see the module docstring). Safe for concurrent `write`s of
    different ids from several threads or processes."""

    def __init__(self, root: Path, meta: dict) -> None:
        self.root = root
        self.meta = meta
        self.robot = RobotRecord(**{**meta["robot"], **_tuples(meta["robot"])})
        self.items = [TrajectoryRecord(**t) for t in meta["trajectories"]]
        self._kinds = {t.id: t.kind for t in self.items}
        r, J = self.robot, len(self.robot.joint_names)
        if J == 0 or not len(r.lower) == len(r.upper) == len(r.velocity_limit) == J:
            raise TypeError(
                f"robot has {J} joint names but {len(r.lower)} lower, {len(r.upper)} upper, "
                f"{len(r.velocity_limit)} velocity limits"
            )

    # ---------------------------------------------------------------- create / open

    @staticmethod
    def create(
        root: str | Path,
        robot: RobotRecord,
        rate_hz: float,
        generator: dict,
        items: list[TrajectoryRecord],
        notes: dict | None = None,
    ) -> Dataset:
        """Make a new dataset directory. `generator` (JSON-serialisable) records how the
        trajectories were made; `notes` anything else worth tracing (e.g. the emulator's
        info). Fails if `root` already holds a dataset."""
        root = Path(root)
        if (root / "meta.json").exists():
            raise DatasetError(f"{root} already holds a dataset; open it or choose another path")
        ids = [t.id for t in items]
        if len(set(ids)) != len(ids):
            raise DatasetError("trajectory ids must be unique")
        bad = [i for i in ids if not i or "/" in i or i.startswith(".")]
        if bad:
            raise DatasetError(f"trajectory ids must be plain file names, got {bad[:3]}")
        meta = {
            "format": DATASET_FORMAT,
            "version": DATASET_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "robot": asdict(robot),
            "rate_hz": float(rate_hz),
            "generator": generator,
            "notes": notes or {},
            "trajectories": [asdict(t) for t in items],
        }
        (root / "trajectories").mkdir(parents=True, exist_ok=True)
        text = json.dumps(meta, indent=1, sort_keys=True).encode()
        atomic_write(root / "meta.json", lambda f: f.write(text))
        return Dataset(root, json.loads(text))

    @staticmethod
    def open(root: str | Path, expect_arm_fingerprint: str | None = None) -> Dataset:
        """Open an existing dataset, optionally refusing one recorded on another arm."""
        root = Path(root)
        path = root / "meta.json"
        if not path.is_file():
            raise DatasetError(f"{root} is not a dataset (no meta.json); run `flextrack collect`")
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path} is unreadable: {e}") from e
        if meta.get("format") != DATASET_FORMAT or meta.get("version") != DATASET_VERSION:
            raise DatasetError(
                f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; "
                f"this code reads {DATASET_FORMAT!r} version {DATASET_VERSION}"
            )
        try:
            ds = Dataset(root, meta)
        except (KeyError, TypeError) as e:
            raise DatasetError(f"{path} is damaged: {e}") from e
        fp = ds.robot.arm_fingerprint
        if expect_arm_fingerprint is not None and fp != expect_arm_fingerprint:
            raise DatasetError(
                f"{root} was recorded on arm {ds.robot.robot_model} (fingerprint {fp}), "
                f"expected fingerprint {expect_arm_fingerprint}"
            )
        return ds

    @staticmethod
    def open_or_create(
        root: str | Path,
        robot: RobotRecord,
        rate_hz: float,
        generator: dict,
        items: list[TrajectoryRecord],
        notes: dict | None = None,
    ) -> Dataset:
        """Resume an existing dataset if it was planned identically, else create it. Refuses
        to mix data from different plans, robots or rates in one directory."""
        root = Path(root)
        if not (root / "meta.json").exists():
            return Dataset.create(root, robot, rate_hz, generator, items, notes)
        ds = Dataset.open(root)
        want = json.loads(json.dumps([asdict(robot), float(rate_hz), generator]))
        have = [ds.meta["robot"], ds.meta["rate_hz"], ds.meta["generator"]]
        for what, w, h in zip(("robot", "rate_hz", "generator"), want, have, strict=True):
            if w != h:
                raise DatasetError(
                    f"{root} holds a dataset with a different {what}: {h} (requested {w}); "
                    "use another --dataset directory"
                )
        if ds.items != list(items):
            raise DatasetError(
                f"{root} plans {len(ds.items)} trajectories, the request has {len(items)} "
                "different ones (counts or seeds differ); use another --dataset directory"
            )
        return ds

    # ---------------------------------------------------------------- trajectories

    def _path(self, tid: str) -> Path:
        return self.root / "trajectories" / f"{tid}.npz"

    def completed(self) -> list[str]:
        """Planned ids whose file is on disk, in plan order."""
        return [t.id for t in self.items if self._path(t.id).is_file()]

    def missing(self, ids: list[str] | None = None) -> list[str]:
        """Of `ids` (default: every planned id), those not yet written, in order."""
        ids = [t.id for t in self.items] if ids is None else list(ids)
        return [i for i in ids if not self._path(i).is_file()]

    def write(
        self,
        tid: str,
        q_d: np.ndarray,
        q: np.ndarray,
        applied: np.ndarray | None = None,
        flags: np.ndarray | None = None,
    ) -> Path:
        """Store one finished trajectory atomically (a reader sees all of it or nothing)."""
        if tid not in self._kinds:
            raise DatasetError(f"trajectory id {tid!r} is not planned in {self.root}")
        J = len(self.robot.joint_names)
        arrays = {"q_d": q_d, "q": q, "applied": q_d if applied is None else applied}
        arrays = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
        n = len(arrays["q_d"])
        for k, v in arrays.items():
            if v.shape != (n, J):
                raise DatasetError(f"{tid}: {k} must be ({n}, {J}), got {v.shape}")
            if not np.isfinite(v).all():
                raise DatasetError(f"{tid}: {k} contains NaN/inf")
        fl = np.zeros(n, np.int64) if flags is None else np.asarray(flags, np.int64)
        if fl.shape != (n,):
            raise DatasetError(f"{tid}: flags must be ({n},), got {fl.shape}")
        path = self._path(tid)
        ensure_free_space(path.parent, sum(v.nbytes for v in arrays.values()) + fl.nbytes,
                          f"writing trajectory {tid}")  # fmt: skip
        atomic_write(path, lambda f: np.savez(f, flags=fl, **arrays))
        return path

    def _read(self, tid: str) -> dict[str, np.ndarray] | str:
        """The file's arrays, checked against the meta (names, shapes, dtypes, finite), or
        what is wrong with it, in a few words."""
        J = len(self.robot.joint_names)
        try:
            with np.load(self._path(tid), allow_pickle=False) as z:
                absent = [k for k in (*_ARRAYS, "flags") if k not in z.files]
                if absent:
                    return f"has no {', '.join(absent)}"
                arrays = {k: z[k] for k in (*_ARRAYS, "flags")}
        except FileNotFoundError:
            raise
        except Exception as e:  # zipfile, zlib, numpy: truncated, bad CRC, not an npz
            return f"does not open ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        n = len(arrays["q_d"])
        for k in _ARRAYS:
            v = arrays[k]
            if v.dtype != np.float64:
                return f"{k} is {v.dtype}, not float64"
            if v.shape != (n, J) or n == 0:
                return f"{k} has shape {v.shape}, meta.json names {J} joints ({n} rows in q_d)"
            if not np.isfinite(v).all():
                return f"{k} contains NaN/inf"
        if arrays["flags"].shape != (n,) or arrays["flags"].dtype.kind not in "iu":
            return (
                f"flags has shape {arrays['flags'].shape} {arrays['flags'].dtype}, want ({n},) int"
            )
        return arrays

    def problem(self, tid: str) -> str | None:
        """What is wrong with trajectory `tid`'s file (None: it is sound, or not there)."""
        try:
            read = self._read(tid)
        except FileNotFoundError:
            return None
        return read if isinstance(read, str) else None

    def set_aside_damaged(self) -> list[tuple[str, str]]:
        """Check every collected file (opens, arrays present, shapes against the meta's
        joints, dtypes, finite) and rename each bad one to `<id>.npz.damaged`, so it counts
        as missing and is collected again. Returns (path, problem) of each, for one line
        apiece."""
        bad = []
        for tid in self.completed():
            why = self.problem(tid)
            if why is not None:
                path = self._path(tid)
                os.replace(path, path.with_name(path.name + ".damaged"))
                bad.append((str(path), why))
        return bad

    def verify(self) -> None:
        """Raise DatasetError, in one line naming the file and the problem, for the first
        collected trajectory that is not sound (the trainer's check before it starts)."""
        for tid in self.completed():
            why = self.problem(tid)
            if why is not None:
                raise DatasetError(
                    f"{self._path(tid)} {why}: rerun `flextrack collect` on this dataset to "
                    "collect it again"
                )

    def load(self, tid: str) -> TrajectoryData:
        path = self._path(tid)
        try:
            read = self._read(tid)
        except FileNotFoundError:
            raise DatasetError(f"trajectory {tid} has not been collected ({path})") from None
        if isinstance(read, str):
            raise DatasetError(f"{path} {read}")
        return TrajectoryData(tid, self._kinds.get(tid, "?"), **read)

    def load_arrays(self, ids: list[str] | None = None) -> list[TrajectoryData]:
        """Every collected trajectory (or those of `ids`), in plan order."""
        return [self.load(t) for t in (self.completed() if ids is None else ids)]

    def fingerprint(self) -> str:
        """Hash of the plan and the bytes of every collected trajectory: changes whenever
        the data a model would be trained on changes."""
        h = hashlib.sha256()
        plan = {k: self.meta[k] for k in ("robot", "rate_hz", "generator", "trajectories")}
        h.update(json.dumps(plan, sort_keys=True).encode())
        for tid in self.completed():
            h.update(tid.encode())
            h.update(hashlib.sha256(self._path(tid).read_bytes()).digest())
        return h.hexdigest()[:16]

    def clean_temporaries(self) -> int:
        """Remove leftovers of writes interrupted by a crash; returns how many."""
        return clean_temporaries(self.root / "trajectories")


def _tuples(robot: dict) -> dict:
    return {k: tuple(v) for k, v in robot.items() if isinstance(v, list)}
