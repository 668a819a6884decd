"""Train the forward GRU or the inverse BiGRU on a collected dataset (paper Sec. III-B, III-C).

    python -m services.inference.train forward --dataset runs/data/train --out fwd.pt
    python -m services.inference.train inverse --dataset runs/data/train --hidden 32
    python -m services.inference.train linear --dataset runs/data/train   # least squares, s
    python -m services.inference.train bench --json   # seconds per 1000 iterations, both

Paper settings by default: Adam lr 1e-3, batch 256 windows drawn at random each iteration,
MSE, 80/20 train/test split, 10000 iterations, T = 50, dropout 0.5 in the forward model.
The split is by TRAJECTORY (whole trajectories are held out), so every test window comes from
motion the network never saw; a split by window would leak, since neighbouring windows overlap
in 49 of 50 samples. Windows are cut on the fly from the stored trajectories (the paper-scale
set would be 1.75 GB as materialised float32 windows). The loss is the MSE of the normalised
residual (each joint weighted by its own residual variance so that the wrist, which moves
little, counts as much as the shoulder); every MSE reported is in rad^2 of the raw output.

Default hidden sizes, by measured test MSE (rad^2): emulator data (SeaArm, default config),
40 trajectories x 2500 samples (8 random + 32 sinusoid, set seed 5), 32 train / 8 test
trajectories, 800 iterations, batch 256, seed 0; "output = input" MSE 1.007e-2:

    model              hidden  params   test MSE   train MSE
    forward (4 layer)       8    4392   1.60e-4    1.87e-4
    forward                16    9008   1.45e-4    1.39e-4   <- default
    forward                32   26304   1.28e-4    1.12e-4
    forward, no FIR skip   16    6551   2.81e-3    4.00e-3
    inverse (2 layer)       8    4976   1.05e-4    1.20e-4
    inverse                16   10560   9.77e-5    8.44e-5   <- default
    inverse                32   30944   8.63e-5    4.79e-5
    inverse, no FIR skip   16    8103   2.41e-4    2.58e-4

32 units gain another ~12 % MSE for ~3x the parameters and ~2.5x the time per iteration (and
the inverse model starts to overfit: train MSE half the test MSE); 16 is the default and
`--hidden 32` is there for the full data set. The linear FIR skip (models.py) is what makes
a few hundred iterations enough: without it the MSE is 2.5x (inverse) to 19x (forward) worse.
Threads: 1 torch thread trained as fast as 2 on this 2-core machine when idle (61.7 vs 111 s
per 1000 forward iterations, hidden 16) and 5x faster when other processes load it.

Paper scale (500 trajectories, 10000 iterations, 1 thread), measured 2026-12-15: one at a
time with the other core busy, forward 449 s (test MSE 3.60e-4; 3.69e-4 before the speed-ups
below), inverse 476 s (2.177e-4, as before); both side by side on the quiet machine, as
`demo` trains them, 361 s and 403 s (same MSEs): iterations and progress evaluations.
Profile of one forward iteration before (CPU ms, loaded host): model forward 25.9 +
backward 37.8, batch assembly 1.4, Adam 2.2 of 67.2; of the GRU time up to a third was page
faults on freshly mapped activations (`retain_freed_memory`), the rest per-op and per-view
overhead and cache misses of all-wave temporaries (fused_gru.py). Evaluations: 100 progress
passes ~21 s (forward) / ~44 s (inverse), the final pass ~19 / ~38 s.
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from services.inference.kind_registry import describe_kinds, get_kind, kind_names
from services.inference.memory import check_taus
from services.inference.models import (
    CheckpointMeta,
    ModelConfig,
    build_model,
    save_checkpoint,
)
from services.inference.splits import split_by_trajectory
from shared.dataset import Dataset, DatasetError, DiskFull, TrajectoryData, ensure_free_space
from shared.robot_description import load_arm

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)


def retain_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse instead of returning it to the kernel.

    Each training iteration allocates and frees tens of MB of activations in blocks of 0.1-10
    MB. By default glibc serves such blocks with mmap (or trims them off the heap when freed),
    so every iteration touches fresh pages: measured 9300 page faults per forward-model
    iteration, which made it ~1.4x slower (CPU ms per iteration, 1 thread, loaded host:
    forward 65 -> 36-45, inverse 62 -> 46-60). Blocks up to 32 MB (glibc's largest mmap
    threshold) now come from the heap, and the heap is not trimmed below 1 GB of free space:
    the process keeps its peak footprint, which this does not raise (max RSS of a paper-scale
    forward training 1.15 GB with and without). False where there is no glibc (no change)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20) and libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError):
        return False
    return bool(ok)


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser and data settings (model architecture is in ModelConfig)."""

    iterations: int = 10000  # paper: converges after 10000
    batch_size: int = 256  # paper: 256 random windows per iteration
    lr: float = 1e-3  # paper: Adam, initial learning rate 1e-3
    test_fraction: float = 0.2  # paper: 80/20 (here by trajectory)
    seed: int = 0  # split, initialisation and batch sampling
    eval_every: int = 100  # iterations between progress-bar MSE evaluations
    eval_windows: int = 2048  # fixed random windows per split for the progress-bar MSE
    final_train_windows: int = 20000  # train-set windows for the final train MSE (subset)
    threads: int = 1  # torch CPU threads: 1 measured as fast as 2 here (see module docstring)
    fused: bool = True  # fused_gru kernels; False trains with torch's nn.GRU (the reference)
    # Keep the weights of the best test-split evaluation, not the last (fine-tuning's early
    # stop on held-out runs, services/inference/adapt.py)
    keep_best: bool = False


@dataclass
class TrainResult:
    model: torch.nn.Module
    meta: CheckpointMeta
    history: list[tuple[int, float, float]] = field(default_factory=list)  # (it, train, test)
    seconds: float = 0.0  # wall time of the iterations (with the progress evaluations)
    cpu_seconds: float = 0.0  # CPU time of the same: the steadier figure on a loaded machine
    # the iteration whose weights the model has (TrainConfig.keep_best: 0 = the start)
    kept_iteration: int = 0


class WindowSet:
    """All windows of a list of trajectories without materialising them: one flat padded input
    buffer and, per window, where it starts and which target row it predicts."""

    def __init__(self, trajs: list[TrajectoryData], config: ModelConfig) -> None:
        if not trajs:
            raise ValueError("no trajectories to cut windows from")
        forward, T = get_kind(config.kind).role == "forward", config.window
        xs, ys, starts = [], [], []
        offset = 0
        for tr in trajs:
            # forward: command rows t-T+1..t -> response row t; inverse: response rows
            # t-T/2..t+T/2-1 -> command row t (models.forward_windows / centered_windows),
            # each input row with its slow-past channels (ModelConfig.model_input)
            x, y = (tr.q_d, tr.q) if forward else (tr.q, tr.q_d)
            x = config.model_input(x)
            lead = T - 1 if forward else T // 2
            tail = 0 if forward else T - T // 2 - 1
            padded = np.concatenate([np.repeat(x[:1], lead, 0), x, np.repeat(x[-1:], tail, 0)])
            xs.append(padded)
            ys.append(y)
            starts.append(offset + np.arange(len(x)))
            offset += len(padded)
        self.x = torch.as_tensor(np.concatenate(xs), dtype=torch.float32)
        self.y = torch.as_tensor(np.concatenate(ys), dtype=torch.float32)
        self.start = torch.as_tensor(np.concatenate(starts))
        self.T = T
        self.anchor = T - 1 if forward else T // 2  # the window's "current" sample
        self.joints = int(self.y.shape[1])
        self._steps = torch.arange(T)

    def __len__(self) -> int:
        return len(self.y)

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Windows (B, T, J) and targets (B, J) for window indices idx."""
        return self.x[self.start[idx, None] + self._steps], self.y[idx]

    def baseline_mse(self, idx: torch.Tensor) -> float:
        """MSE (rad^2) of "output = input": the current sample of the window as prediction."""
        w, y = self.batch(idx)
        return float(((w[:, self.anchor, : self.joints] - y) ** 2).mean())


def adam(model: torch.nn.Module, lr: float) -> torch.optim.Adam:
    """The paper's optimiser. `fused=True`: torch's single-kernel CPU Adam, the same update
    as the default per-parameter loop (tests/test_training_speed.py) in a fifth of the time
    (measured 0.09 vs 0.47 ms a step for these models, 1 thread)."""
    return torch.optim.Adam(model.parameters(), lr=lr, fused=True)


EVAL_CHUNK = 1024  # windows per evaluation pass. Measured (CPU ms per 1000 windows, 1
# thread, loaded host): forward 61 / 52 / 47 / 58, inverse 103 / 79 / 87 / 120 at 256 / 512 /
# 1024 / 4096: bigger batches outgrow the cache, smaller ones pay per-op overhead


@torch.no_grad()
def evaluate(
    model: torch.nn.Module, data: WindowSet, idx: torch.Tensor, chunk: int = EVAL_CHUNK
) -> float:
    """MSE (rad^2) of the model in eval mode over the windows idx."""
    return float(evaluate_joints(model, data, idx, chunk).mean())


@torch.no_grad()
def evaluate_joints(
    model: torch.nn.Module, data: WindowSet, idx: torch.Tensor, chunk: int = EVAL_CHUNK
) -> np.ndarray:
    """MSE (rad^2) per joint of the model in eval mode over the windows idx, (J,)."""
    was_training = model.training
    model.eval()
    total = torch.zeros(data.y.shape[1], dtype=torch.float64)
    for i in range(0, len(idx), chunk):
        w, y = data.batch(idx[i : i + chunk])
        total += ((model(w) - y) ** 2).sum(0).double()
    model.train(was_training)
    return (total / len(idx)).numpy()


def train(
    dataset: Dataset,
    model_config: ModelConfig,
    config: TrainConfig = TrainConfig(),
    progress: bool | str = True,
    init: torch.nn.Module | None = None,
) -> TrainResult:
    """Train one model on `dataset`; returns the model (eval mode) and its checkpoint meta.

    `init`: start from a copy of this trained model (its weights and normalisation) instead of
    a new one: fine-tuning (services/inference/adapt.py). `init` itself is not changed.

    `progress`: "lines" prints `progress IT TOTAL TEST_MSE` lines on stdout (the coordinator
    draws them as bars, one per model); True a readable line on stderr per evaluation; False
    nothing.
    """
    torch.set_num_threads(max(1, config.threads))
    retain_freed_memory()
    torch.manual_seed(config.seed)
    trajs = dataset.load_arrays()
    ids = [t.id for t in trajs]
    train_ids, test_ids = split_by_trajectory(ids, config.test_fraction, config.seed)
    by_id = {t.id: t for t in trajs}
    train_set = WindowSet([by_id[i] for i in train_ids], model_config)
    test_set = WindowSet([by_id[i] for i in test_ids], model_config)
    gen = torch.Generator().manual_seed(config.seed)
    if init is None:
        model = build_model(model_config)
        model.fit_normalisation(*train_set.batch(_sample(train_set, 50000, gen)))
    else:
        model = copy.deepcopy(init)
    model.fused = config.fused
    bar = _Progress(progress, config.iterations, model_config.kind)
    t0, c0 = time.monotonic(), time.process_time()
    try:
        history, kept = _optimise(model, train_set, test_set, config, gen, bar)
    finally:
        bar.close()
    seconds, cpu_seconds = time.monotonic() - t0, time.process_time() - c0
    model.eval()
    all_test = torch.arange(len(test_set))
    test_joints = evaluate_joints(model, test_set, all_test)  # the fit check's promise
    train_mse = evaluate(model, train_set, _sample(train_set, config.final_train_windows, gen))
    meta = CheckpointMeta(
        config=model_config,
        joint_names=dataset.robot.joint_names,
        arm_fingerprint=dataset.robot.arm_fingerprint,
        dataset_fingerprint=dataset.fingerprint(),
        train_mse=train_mse,
        test_mse=float(test_joints.mean()),
        test_mse_per_joint=tuple(float(v) for v in test_joints),
        iterations=config.iterations,
        rate_hz=float(dataset.meta["rate_hz"]),
        robot_model=dataset.robot.robot_model,
        dataset_path=str(dataset.root),
        baseline_test_mse=test_set.baseline_mse(all_test),
        test_trajectories=tuple(test_ids),
        parameters=model.parameter_count(),
    )
    return TrainResult(model, meta, history, seconds, cpu_seconds, kept)


def _sample(ws: WindowSet, n: int, gen: torch.Generator) -> torch.Tensor:
    """Up to n distinct random window indices of ws."""
    return torch.randperm(len(ws), generator=gen)[: min(n, len(ws))]


def _optimise(
    model: torch.nn.Module,
    train_set: WindowSet,
    test_set: WindowSet,
    config: TrainConfig,
    gen: torch.Generator,
    bar: _Progress,
) -> tuple[list[tuple[int, float, float]], int]:
    """The Adam iterations: (iteration, train MSE, test MSE) every `eval_every`, and the
    iteration whose weights the model ends with."""
    eval_train = _sample(train_set, config.eval_windows, gen)
    eval_test = _sample(test_set, config.eval_windows, gen)
    opt = adam(model, config.lr)
    out_std = model.out_std
    history: list[tuple[int, float, float]] = []
    best = (  # the starting point counts: fine-tuning may only make the held-out fit worse
        (evaluate(model, test_set, eval_test), 0, copy.deepcopy(model.state_dict()))
        if config.keep_best
        else (math.inf, config.iterations, {})
    )
    model.train()
    for it in range(1, config.iterations + 1):
        idx = torch.randint(len(train_set), (config.batch_size,), generator=gen)
        w, y = train_set.batch(idx)
        loss = (((model(w) - y) / out_std) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it % config.eval_every == 0 or it == config.iterations:
            train_mse = evaluate(model, train_set, eval_train)
            history.append((it, train_mse, evaluate(model, test_set, eval_test)))
            if config.keep_best and history[-1][2] < best[0]:
                best = (history[-1][2], it, copy.deepcopy(model.state_dict()))
        bar.update(it, history[-1] if history else None)
    if config.keep_best:
        model.load_state_dict(best[2])
    return history, best[1]


PAPER_TEST_WINDOWS = 100 * 2500  # paper scale: 20 % of 500 trajectories x 2500 samples


def benchmark_training(
    kinds: tuple[str, ...] = ("forward", "inverse"),
    iterations: int = 30,
    batch_size: int = 256,
    threads: int = 1,
    configs: dict[str, ModelConfig] | None = None,
    reference: bool = True,
    train_config: TrainConfig = TrainConfig(),
) -> dict:
    """Seconds per 1000 training iterations for each model kind on this CPU (random data of
    the real shape: the cost does not depend on the values), and the projected wall time of a
    paper-scale `train` run: `train_config.iterations` iterations, the progress evaluations
    every `eval_every` iterations and the final evaluation (all paper-scale test windows and
    `final_train_windows` train windows). With `reference`, the same for torch's own nn.GRU
    (`model.fused = False`). CPU seconds are given too: on a loaded machine they are the
    steadier figure."""
    torch.set_num_threads(max(1, threads))
    retain_freed_memory()  # as `train` does
    tc = train_config
    evals = tc.iterations // tc.eval_every * 2 * tc.eval_windows
    evals += PAPER_TEST_WINDOWS + tc.final_train_windows
    out: dict = {"seconds_per_1000_iterations": {}, "cpu_seconds_per_1000_iterations": {}}
    out["paper_scale_seconds_projected"] = {}
    if reference:
        out["reference"] = {"seconds_per_1000_iterations": {}, "paper_scale_seconds_projected": {}}
    for kind in kinds:
        cfg = (configs or {}).get(kind) or ModelConfig.default(kind)
        for fused in (True, False) if reference else (True,):
            torch.manual_seed(0)
            model = build_model(cfg)
            model.fused = fused
            wall, cpu, per_window = _time_training(model, iterations, batch_size)
            paper = tc.iterations * wall + evals * per_window
            if fused:
                out["seconds_per_1000_iterations"][kind] = wall * 1000
                out["cpu_seconds_per_1000_iterations"][kind] = cpu * 1000
                out["paper_scale_seconds_projected"][kind] = paper
                out.setdefault("eval_ms_per_1000_windows", {})[kind] = per_window * 1e6
            else:
                out["reference"]["seconds_per_1000_iterations"][kind] = wall * 1000
                out["reference"]["paper_scale_seconds_projected"][kind] = paper
    out["torch_threads"] = torch.get_num_threads()
    return out


def _time_training(
    model: torch.nn.Module, iterations: int, batch_size: int
) -> tuple[float, float, float]:
    """(wall s, CPU s) per training iteration, wall s per evaluated window (eval mode)."""
    cfg = model.config
    w = torch.randn(batch_size, cfg.window, cfg.input_width)
    y = torch.randn(batch_size, cfg.joints)
    opt = adam(model, 1e-3)
    model.train()
    for i in range(iterations + 3):  # 3 warm-up iterations (allocator, thread pool)
        if i == 3:
            t0, c0 = time.perf_counter(), time.process_time()
        loss = ((model(w) - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    wall = (time.perf_counter() - t0) / iterations
    cpu = (time.process_time() - c0) / iterations
    model.eval()
    windows = torch.randn(4 * EVAL_CHUNK, cfg.window, cfg.input_width)
    with torch.no_grad():
        model(windows[:256])
        t0 = time.perf_counter()
        for i in range(0, len(windows), EVAL_CHUNK):  # as `evaluate` does
            model(windows[i : i + EVAL_CHUNK])
        per_window = (time.perf_counter() - t0) / len(windows)
    return wall, cpu, per_window


class _Progress:
    """The trainer's progress, as lines (a bar is the caller's: the coordinator draws these
    lines with its one progress layout, services/coordinator/runs/progress.py).

    "lines": `progress IT TOTAL TEST_MSE` on stdout at every evaluation (the protocol the
    coordinator reads); True: a readable line on stderr at every evaluation; False: nothing."""

    def __init__(self, mode: bool | str, total: int, kind: str) -> None:
        self.lines = mode == "lines"
        self.text = bool(mode) and not self.lines
        self.total, self.kind = total, kind
        self.t0 = time.monotonic()

    def update(self, it: int, last: tuple[int, float, float] | None) -> None:
        if not last or last[0] != it:
            return
        if self.lines:
            print(f"progress {it} {self.total} {last[2]:.6e}", flush=True)
        elif self.text:
            print(
                f"train {self.kind} {it}/{self.total}: train MSE {last[1]:.3e}, test MSE "
                f"{last[2]:.3e} rad² ({time.monotonic() - self.t0:.0f} s)",
                file=sys.stderr, flush=True,
            )  # fmt: skip

    def close(self) -> None:
        pass


def _memory_arg(text: str) -> tuple[float, ...]:
    """`--memory 0.5,1.5,4` or `--memory none`."""
    if text.strip().lower() in ("none", "0", ""):
        return ()
    try:
        return check_taus(tuple(float(t) for t in text.split(",")))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.inference.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("kind", nargs="?", choices=[*kind_names(), "bench"])
    p.add_argument("--list", action="store_true", help="the model kinds (with --json: as JSON)")
    p.add_argument("--dataset", type=Path, help="dataset directory (flextrack collect)")
    p.add_argument("--out", type=Path, help="checkpoint path (default runs/models/<kind>.pt)")
    p.add_argument("--iterations", type=int, default=TrainConfig.iterations)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--hidden", type=int, help="GRU hidden units (default per model kind)")
    p.add_argument("--layers", type=int, help="GRU layers (default 4 forward, 2 inverse)")
    p.add_argument("--dropout", type=float, help="between GRU layers (default 0.5 forward)")
    p.add_argument("--window", type=int, default=50, help="T, samples per window")
    p.add_argument(
        "--memory", type=_memory_arg, default=None, metavar="S,S,..|none",
        help="slow-past time constants, s (inverse kinds; default 0.5,1.5,4; none: the paper's)",
    )  # fmt: skip
    p.add_argument(
        "--no-linear-skip", action="store_true", help="the paper's plain GRU (no FIR skip term)"
    )
    p.add_argument("--seed", type=int, default=TrainConfig.seed)
    p.add_argument("--threads", type=int, default=TrainConfig.threads, help="torch CPU threads")
    p.add_argument("--test-fraction", type=float, default=TrainConfig.test_fraction)
    p.add_argument(
        "--reference-gru", action="store_true", help="train with torch's nn.GRU, not fused_gru"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--progress-lines",
        action="store_true",
        help="progress as `progress IT TOTAL TEST_MSE` lines on stdout instead of a bar",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object with the result")
    p.add_argument(
        "--untrained", action="store_true",
        help="write the kind's default architecture for this arm, untrained (no --dataset): "
        "what a robustness test serves when accuracy does not matter",
    )  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.list:
        return _list_kinds(args.json)
    if args.kind == "bench":
        return _bench(args)
    if args.untrained and args.kind is not None:
        return _untrained(args)
    if args.kind is None or args.dataset is None:
        print("error: KIND and --dataset DIR (written by `flextrack collect`) are required; "
              f"kinds: {', '.join(kind_names())}", file=sys.stderr)  # fmt: skip
        return 2
    arm = load_arm()
    try:
        dataset = Dataset.open(args.dataset, expect_arm_fingerprint=arm.fingerprint())
        check_dataset(dataset, tuple(arm.joint_names))
        out = args.out or Path("runs/models") / f"{args.kind}.pt"
        ensure_free_space(out.parent, CHECKPOINT_ROOM, f"training {args.kind} into {out}")
    except (DatasetError, DiskFull) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    kind = get_kind(args.kind)
    if kind.fit is not None:
        return _fit(args, dataset, out)
    cfg = _model_config(args, dataset)
    tc = TrainConfig(
        iterations=args.iterations, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
        threads=args.threads, test_fraction=args.test_fraction, fused=not args.reference_gru,
    )  # fmt: skip
    print(
        f"{args.kind} model {cfg}: {build_model(cfg).parameter_count()} parameters", file=sys.stderr
    )
    progress = "lines" if args.progress_lines else not args.quiet
    result = train(dataset, cfg, tc, progress=progress)
    try:
        save_checkpoint(out, result.model, result.meta)
    except DiskFull as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    m = result.meta
    _summary(args, out, m, result.seconds, result.cpu_seconds)
    return 0 if math.isfinite(m.test_mse) else 1


def _untrained(args: argparse.Namespace) -> int:
    """`KIND --untrained --out PATH`: the default architecture, its initial weights."""
    arm = load_arm()
    torch.manual_seed(args.seed)
    model = build_model(ModelConfig.default(args.kind, arm.dof))
    out = args.out or Path("runs/models") / f"{args.kind}.pt"
    meta = CheckpointMeta(
        config=model.config, joint_names=tuple(arm.joint_names), arm_fingerprint=arm.fingerprint(),
        dataset_fingerprint="untrained", train_mse=float("nan"), test_mse=float("nan"),
        iterations=0, robot_model=arm.robot_model, parameters=model.parameter_count(),
    )  # fmt: skip
    save_checkpoint(out, model, meta)
    print(f"saved {out}: {args.kind}, untrained, {meta.parameters} parameters")
    return 0


def _list_kinds(as_json: bool) -> int:
    """`--list`: every registered model kind (the coordinator reads the JSON)."""
    kinds = describe_kinds()
    if as_json:
        print(json.dumps(kinds))
        return 0
    for k in kinds:
        print(f"{k['name']:10s} {k['role']:8s} {k['trainer']:9s} {k['summary']}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    res = benchmark_training(threads=args.threads)
    if args.json:
        print(json.dumps(res))
        return 0
    ref = res["reference"]
    for k, s in res["seconds_per_1000_iterations"].items():
        print(
            f"{k:8s} {s:6.1f} s / 1000 iterations, paper scale "
            f"{res['paper_scale_seconds_projected'][k] / 60:.1f} min "
            f"(nn.GRU: {ref['seconds_per_1000_iterations'][k]:.1f} s, "
            f"{ref['paper_scale_seconds_projected'][k] / 60:.1f} min)"
        )
    return 0


def _model_config(args: argparse.Namespace, dataset: Dataset) -> ModelConfig:
    """The kind's default architecture with the command line's overrides."""
    cfg = ModelConfig.default(args.kind, len(dataset.robot.joint_names))
    overrides = {
        k: getattr(args, k) for k in ("hidden", "layers", "dropout") if getattr(args, k) is not None
    }
    if args.memory is not None and get_kind(args.kind).inverse:
        overrides["memory_s"] = args.memory
    rate = float(dataset.meta["rate_hz"])
    return replace(
        cfg, window=args.window, linear_skip=not args.no_linear_skip, rate_hz=rate, **overrides
    )


def _summary(
    args: argparse.Namespace, out: Path, m: CheckpointMeta, seconds: float, cpu_seconds: float
) -> None:
    """The result: one JSON object (--json) or one line."""
    summary = {
        "kind": args.kind, "checkpoint": str(out), "parameters": m.parameters,
        "iterations": m.iterations, "seconds": round(seconds, 2),
        "cpu_seconds": round(cpu_seconds, 2),
        "train_mse": m.train_mse, "test_mse": m.test_mse,
        "baseline_test_mse": m.baseline_test_mse, "test_trajectories": len(m.test_trajectories),
        "dataset_fingerprint": m.dataset_fingerprint,
    }  # fmt: skip
    if args.json:
        print(json.dumps(summary))
        return
    how = f"{m.iterations} iterations" if m.iterations else "fitted"
    print(
        f"saved {out}: {args.kind}, {m.parameters} parameters, {how} in {seconds:.1f} s; "
        f"test MSE {m.test_mse:.3e} rad² (output = input: {m.baseline_test_mse:.3e}), "
        f"train MSE {m.train_mse:.3e} rad²"
    )


CHECKPOINT_ROOM = 32 * 1024 * 1024  # a checkpoint (paper size: ~1 MB) and its temporary


def check_dataset(dataset: Dataset, joint_names: tuple[str, ...]) -> None:
    """Refuse, in one line naming the file and the problem, a dataset the trainer cannot
    use: too few trajectories, joint names other than the arm's, a file that does not open
    or whose arrays disagree with its meta.json (before any training time is spent)."""
    done = dataset.completed()
    if len(done) < 2:
        raise DatasetError(
            f"{dataset.root} has {len(done)} collected trajectories; "
            "training needs at least 2 (one is held out): run `flextrack collect`"
        )
    if dataset.robot.joint_names != joint_names:
        raise DatasetError(
            f"{dataset.root / 'meta.json'} names joints {list(dataset.robot.joint_names)}, "
            f"this arm's are {list(joint_names)}"
        )
    dataset.verify()


def _fit(args: argparse.Namespace, dataset: Dataset, out: Path) -> int:
    """A closed-form kind (`linear`: least squares, seconds): its own fit, no iterations."""
    t0, c0 = time.monotonic(), time.process_time()
    fit = get_kind(args.kind).fit
    model, m = fit(dataset, args.window, args.test_fraction, args.seed, args.memory)
    seconds, cpu_seconds = time.monotonic() - t0, time.process_time() - c0
    try:
        save_checkpoint(out, model, m)
    except DiskFull as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    _summary(args, out, m, seconds, cpu_seconds)
    return 0 if math.isfinite(m.test_mse) else 1


if __name__ == "__main__":
    sys.exit(main())
