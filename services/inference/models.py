"""The two learned models of the paper, their checkpoints and whole-trajectory window helpers.

    >>> cfg = ModelConfig(kind="forward", joints=7, window=50, hidden=32, layers=4, dropout=0.5)
    >>> model = ForwardGRU(cfg)
    >>> model.fit_normalisation(inputs, targets)    # windows (M, T, J), targets (M, J), rad
    >>> q_next = model(windows)                     # (B, T, J) rad -> (B, J) rad
    >>> q_pred = model(forward_windows(u, cfg.window))   # whole trajectory (N, J) -> (N, J)
    >>> save_checkpoint("fwd.pt", model, meta)
    >>> model, meta = load_checkpoint("fwd.pt", expect_arm_fingerprint=load_arm().fingerprint())

Both models take and return RAW joint angles in rad; the per-joint normalisation lives inside
the module as buffers (saved with the weights), so no caller can forget or mismatch it.

Both models predict a *residual* around an anchor sample of their input window (the forward
model around the last commanded setpoint u(t+T-1), the inverse model around the window centre
q(t)), i.e. output = anchor + out_mean + out_std * net(normalised window). A flexible joint's
response is the command plus a small lag/overshoot; learning only that small difference puts the
network's precision where the tracking error is (without it a small GRU spends its capacity
reproducing the absolute angle and cannot beat "output = input"). `ModelConfig.residual=False`
gives the plain formulation for comparison. For the same reason the GRU sees every sample
twice: normalised absolute angle (configuration-dependent effects such as gravity) and
normalised deviation from the anchor sample (the local motion: a few mrad per tick would be
invisible at the scale of the joint's whole range). The output head starts at zero.

`ModelConfig.linear_skip` (default on) adds a linear FIR map of the anchor-relative window to
the GRU's output: the spring-and-servo part of a flexible joint is close to linear, the FIR
term learns it within a few hundred iterations and the GRU learns what is left (coupling,
gravity, friction). Measured on emulator data it cuts the test MSE by a large factor at equal
iterations (numbers in services/inference/train.py); `linear_skip=False` is the paper's
plain GRU + linear head.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from services.inference.fused_gru import gru_sequence
from services.inference.kind_registry import get_kind
from services.inference.memory import check_taus, with_memory, with_memory_torch
from shared.dataset import atomic_write, clean_temporaries, ensure_free_space
from shared.errors import FlextrackError

CHECKPOINT_FORMAT = "flextrack-checkpoint"
CHECKPOINT_VERSION = 1
# The inverse kinds' slow-past channels, s (issue 23; the ablation in docs/results/memory):
# 0.5 / 1.5 / 4 s span the integral loop's ~1.6 s double pole on both sides.
DEFAULT_MEMORY_S = (0.5, 1.5, 4.0)


class CheckpointError(FlextrackError, RuntimeError):
    """A checkpoint file is unreadable, of an unknown version, or for another robot."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of one model; stored in the checkpoint so it can be rebuilt exactly."""

    kind: str = "forward"  # a registered model kind (services/inference/kinds.py): "forward"
    # (causal GRU, q_d window -> q), "inverse" (BiGRU), "linear" (least-squares FIR), ...
    joints: int = 7  # J: joints in and out (the paper models all 7 jointly for coupling)
    window: int = 50  # T: samples per input window (paper: 50 at 100 Hz = 0.5 s)
    hidden: int = 16  # GRU hidden units per layer (per direction for the BiGRU)
    layers: int = 4  # stacked GRU layers (paper: 4 forward, 2 inverse)
    dropout: float = 0.5  # between GRU layers, training only (paper: 0.5, forward model)
    residual: bool = True  # predict output - anchor sample (see module docstring)
    linear_skip: bool = True  # add a linear (FIR) map of the window to the GRU output
    # Time constants (s) of the slow-past channels each input sample carries (memory.py):
    # Baxter's integral position loop remembers seconds, the window 0.5 s. () = none (the
    # paper's models, and every checkpoint written before issue 23). The forward model's ILC
    # differentiates through them too (ilc.rest_windows, gauss_newton.WindowJacobian).
    memory_s: tuple[float, ...] = ()
    rate_hz: float = 100.0  # sample rate the memory's time constants are counted at

    def __post_init__(self) -> None:
        object.__setattr__(self, "memory_s", check_taus(tuple(self.memory_s)))
        role = get_kind(self.kind).role  # ConfigError (a ValueError) for an unknown kind
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        for name in ("joints", "window", "hidden", "layers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if role == "inverse" and self.window < 2:
            raise ValueError(f"the inverse model needs window >= 2, got {self.window}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @staticmethod
    def default(kind: str, joints: int = 7) -> ModelConfig:
        """The kind's default architecture (its registry entry, services/inference/kinds.py)."""
        return get_kind(kind).default(joints)

    @property
    def input_width(self) -> int:
        """Columns of one input sample: the joints, then their slow-past channels."""
        return self.joints * (1 + len(self.memory_s))

    def model_input(self, x):
        """A whole trajectory (N, J) rad as the model reads it: (N, input_width), numpy."""
        return with_memory(x, self.memory_s, self.rate_hz)


_NORM_KEYS = ("in_mean", "in_std", "rel_std", "out_mean", "out_std")


@dataclass(frozen=True)
class Normalisation:
    """Per-joint affine maps (rad). Network input per sample: (x - in_mean) / in_std and
    (x - anchor) / rel_std; output y = anchor + out_mean + out_std * y_n (anchor 0 without
    residual)."""

    in_mean: tuple[float, ...]  # where the joint usually is
    in_std: tuple[float, ...]  # how far it ranges
    rel_std: tuple[float, ...]  # how far a window strays from its anchor sample
    out_mean: tuple[float, ...]  # mean residual (e.g. a steady gravity sag)
    out_std: tuple[float, ...]  # residual spread: the loss weights joints by 1 / out_std^2
    # how far each slow-past channel strays from the anchor sample (K J values; () without)
    mem_std: tuple[float, ...] = ()

    @staticmethod
    def identity(joints: int, channels: int = 0) -> Normalisation:
        z, o = (0.0,) * joints, (1.0,) * joints
        return Normalisation(z, o, o, z, o, (1.0,) * channels)


class _WindowModel(nn.Module):
    """Shared plumbing: shape checks, normalisation buffers, residual anchor."""

    config: ModelConfig
    KIND = ""  # the ModelConfig.kind this class implements
    BIDIRECTIONAL = False

    def __init__(self, config: ModelConfig, normalisation: Normalisation | None = None) -> None:
        if config.kind != self.KIND:
            raise ValueError(
                f"{type(self).__name__} needs a ModelConfig with kind={self.KIND!r}, "
                f"got {config.kind!r}"
            )
        super().__init__()
        self.config = config
        J = config.joints
        M = config.input_width - J  # slow-past channels (K J)
        # input per sample: normalised absolute angle, deviation from the anchor (2 J), and
        # the slow-past channels' deviation from the anchor (K J)
        self.gru = nn.GRU(
            2 * J + M,
            config.hidden,
            num_layers=config.layers,
            batch_first=True,
            bidirectional=self.BIDIRECTIONAL,
            dropout=config.dropout if config.layers > 1 else 0.0,
        )
        for name in _NORM_KEYS:
            self.register_buffer(name, torch.zeros(J))
        self.register_buffer("mem_std", torch.ones(M))
        self.set_normalisation(normalisation or Normalisation.identity(J, M))
        # the linear part of the joint dynamics as an FIR term (plus the slow past at the
        # window's first sample, as the `linear` baseline has it): learned in a few hundred
        # steps
        self.skip = _zero_linear(config.window * J + M, J) if config.linear_skip else None
        # fused_gru.gru_sequence instead of nn.GRU's own kernels: same parameters and maths,
        # faster forward + backward on CPU; False runs torch's own implementation (reference)
        self.fused = True

    def anchor_index(self) -> int:
        """Which sample of the window the residual is taken around."""
        raise NotImplementedError

    def _core(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def _sequence(self, x: Tensor) -> Tensor:
        """All GRU outputs (B, T, H * directions) for the normalised input x (B, T, 2 J)."""
        return gru_sequence(self.gru, x) if self.fused else self.gru(x)[0]

    def set_normalisation(self, n: Normalisation) -> None:
        J = self.config.joints
        for name in _NORM_KEYS:
            v = torch.as_tensor(getattr(n, name), dtype=torch.float32)
            if v.shape != (J,):
                raise ValueError(f"normalisation {name} must have {J} values, got {tuple(v.shape)}")
            if name.endswith("std") and not bool((v > 0).all()):
                raise ValueError(f"normalisation {name} must be > 0, got {v.tolist()}")
            getattr(self, name).copy_(v)
        m = torch.as_tensor(n.mem_std, dtype=torch.float32)
        if m.shape != self.mem_std.shape or not bool((m > 0).all()):
            raise ValueError(
                f"normalisation mem_std must be {self.mem_std.numel()} values > 0, got {m.tolist()}"
            )
        self.mem_std.copy_(m)

    def normalisation(self) -> Normalisation:
        base = (tuple(float(x) for x in getattr(self, k)) for k in _NORM_KEYS)
        return Normalisation(*base, mem_std=tuple(float(x) for x in self.mem_std))

    @torch.no_grad()
    def fit_normalisation(self, windows: Tensor, targets: Tensor, min_std: float = 1e-4) -> None:
        """Set the buffers from training data: windows (M, T, input_width), targets (M, J),
        rad.

        `min_std` (rad) keeps a joint that barely moves in the data from being amplified."""
        windows = torch.as_tensor(windows, dtype=torch.float32)
        targets = torch.as_tensor(targets, dtype=torch.float32)
        self._check(windows)
        if targets.shape != (windows.shape[0], self.config.joints):
            raise ValueError(
                f"targets must be (M={windows.shape[0]}, J={self.config.joints}), "
                f"got {tuple(targets.shape)}"
            )
        J = self.config.joints
        raw = windows[..., :J]
        flat = raw.reshape(-1, J)
        rel = (raw - raw[:, self.anchor_index(), None, :]).reshape(-1, J)
        mem = self._memory(windows, raw[:, self.anchor_index()], normalise=False)
        y = targets - self._anchor(raw)
        self.set_normalisation(
            Normalisation(
                tuple(flat.mean(0).tolist()),
                tuple(flat.std(0).clamp_min(min_std).tolist()),
                tuple(rel.pow(2).mean(0).sqrt().clamp_min(min_std).tolist()),
                tuple(y.mean(0).tolist()),
                tuple(y.std(0).clamp_min(min_std).tolist()),
                tuple(mem.flatten(0, 1).pow(2).mean(0).sqrt().clamp_min(min_std).tolist()),
            )
        )

    def _memory(self, window: Tensor, anchor: Tensor, normalise: bool = True) -> Tensor:
        """The slow-past channels (B, T, K J) as deviations from the anchor sample."""
        J = self.config.joints
        K = len(self.config.memory_s)
        mem = window[..., J:] - anchor.repeat(1, K)[:, None, :]
        return mem / self.mem_std if normalise else mem

    def _anchor(self, window: Tensor) -> Tensor:
        if not self.config.residual:
            return torch.zeros_like(window[:, 0, :])
        return window[:, self.anchor_index(), :]

    def _check(self, window: Tensor) -> None:
        T, D = self.config.window, self.config.input_width
        if window.ndim != 3 or window.shape[1] != T or window.shape[2] != D:
            raise ValueError(
                f"{type(self).__name__} expects a window (B, T={T}, {D}) in rad (J="
                f"{self.config.joints} joints + their slow-past channels), "
                f"got {tuple(window.shape)}"
            )

    def forward(self, window: Tensor) -> Tensor:
        """window (B, T, input_width) rad -> (B, J) rad. Differentiable w.r.t. the window."""
        self._check(window)
        raw = window[..., : self.config.joints]
        anchor = raw[:, self.anchor_index()]
        absolute = (raw - self.in_mean) / self.in_std
        relative = (raw - anchor[:, None, :]) / self.rel_std
        mem = self._memory(window, anchor)
        y = self._core(torch.cat([absolute, relative, mem], dim=-1))
        if self.skip is not None:
            y = y + self.skip(torch.cat([relative.flatten(1), mem[:, 0]], dim=1))
        return self._anchor(raw) + self.out_mean + self.out_std * y

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


class ForwardGRU(_WindowModel):
    """Forward dynamics (paper Fig. 3a): q_d(t .. t+T-1) -> q(t+T), a causal stacked GRU whose
    last hidden state feeds a linear head. In array rows: command rows t-T+1..t -> response
    row t (see `forward_windows`)."""

    KIND = "forward"

    def __init__(self, config: ModelConfig, normalisation: Normalisation | None = None) -> None:
        super().__init__(config, normalisation)
        self.head = _zero_linear(config.hidden, config.joints)

    def anchor_index(self) -> int:
        return self.config.window - 1  # the most recent command

    def _core(self, x: Tensor) -> Tensor:
        return self.head(self._sequence(x)[:, -1, :])


class InverseBiGRU(_WindowModel):
    """Inverse dynamics (paper Fig. 3b): q(t-T/2 .. t+T/2-1) -> q_d(t), a bidirectional GRU;
    the head reads the forward direction's last state and the backward direction's first
    state, each of which has seen the whole window."""

    KIND = "inverse"
    BIDIRECTIONAL = True

    def __init__(self, config: ModelConfig, normalisation: Normalisation | None = None) -> None:
        super().__init__(config, normalisation)
        self.head = _zero_linear(2 * config.hidden, config.joints)

    def anchor_index(self) -> int:
        return self.config.window // 2  # sample t of the window t-T/2 .. t+T/2-1

    def _core(self, x: Tensor) -> Tensor:
        out = self._sequence(x)
        H = self.config.hidden
        return self.head(torch.cat([out[:, -1, :H], out[:, 0, H:]], dim=-1))


def _zero_linear(n_in: int, n_out: int) -> nn.Linear:
    """Output head starting at zero: an untrained model predicts anchor + mean residual, which
    is already no worse than "output = input"; training only improves from there."""
    head = nn.Linear(n_in, n_out)
    nn.init.zeros_(head.weight)
    nn.init.zeros_(head.bias)
    return head


def build_model(config: ModelConfig, normalisation: Normalisation | None = None) -> nn.Module:
    """A new (untrained) model of `config`'s kind, by its registry entry."""
    return get_kind(config.kind).build(config, normalisation)


# ---------------------------------------------------------------- whole-trajectory helpers


def forward_windows(u: Tensor, T: int) -> Tensor:
    """Causal windows of a command trajectory for the forward model.

    u (..., N, J) rad -> (..., N, T, J) where row t is u(t-T+1 .. t), so `model(row t)`
    predicts response row t. Row convention (docs/protocol.md, the dataset, control.track and
    metrics.tracking_error all use it): response row t is the state one tick after command row t
    was sent, and the tracking error compares response row t with q_d row t. In the paper's
    time notation this is exactly q_d(t'..t'+T-1) -> q(t'+T) with t' = t-T+1: the paper's q(t)
    is measured when q_d(t) is sent, i.e. response row t-1. So ILC compares
    `model(forward_windows(u, T))` row t directly with q_d row t.

    Samples before the start are u[0]: trajectories start at rest, and collection resets the
    robot at rest at u[0] first, so the padding is what physically happened. Built with
    pad + unfold, hence differentiable w.r.t. u (ILC backpropagates through it)."""
    _check_traj(u, T)
    pad = u[..., :1, :].expand(*u.shape[:-2], T - 1, u.shape[-1])
    padded = torch.cat([pad, u], dim=-2)  # (..., N+T-1, J)
    return padded.unfold(-2, T, 1).transpose(-1, -2)


def centered_windows(x: Tensor, T: int) -> Tensor:
    """Centred windows for the bidirectional inverse model.

    x (..., N, J) rad -> (..., N, T, J) where row t is x(t-T//2 .. t-T//2+T-1) (for even T:
    t-T/2 .. t+T/2-1, the paper's BRNN window), so `model(row t)` estimates q_d(t): in training
    x is the response (rows as in `forward_windows`) and the target the command row t; in use
    x is the desired trajectory and the output the feedforward command row t. Samples
    outside the trajectory repeat the first/last sample: trajectories start and end at rest.
    Differentiable w.r.t. x."""
    _check_traj(x, T)
    h = T // 2
    lead = x[..., :1, :].expand(*x.shape[:-2], h, x.shape[-1])
    tail = x[..., -1:, :].expand(*x.shape[:-2], T - h - 1, x.shape[-1])
    padded = torch.cat([lead, x, tail], dim=-2)  # (..., N+T-1, J)
    return padded.unfold(-2, T, 1).transpose(-1, -2)


def _check_traj(x: Tensor, T: int) -> None:
    if x.ndim < 2 or x.shape[-2] < 1:
        raise ValueError(f"expected a trajectory (..., N, J) with N >= 1, got {tuple(x.shape)}")
    if T < 1:
        raise ValueError(f"window length T must be >= 1, got {T}")


def predict_trajectory(model: _WindowModel, x: Tensor, chunk: int = 4096) -> Tensor:
    """Run a model over a whole trajectory x (N, J) rad -> (N, J) rad.

    Forward model: x is the command u, row t of the result is the predicted q(t).
    Inverse model: x is the desired q_d, row t is the feedforward q_f(t) = BRNN(q_d window).
    Chunked to bound memory; keeps the autograd graph (wrap in torch.no_grad() if unneeded)."""
    T = model.config.window
    cfg = model.config
    x = with_memory_torch(x, cfg.memory_s, cfg.rate_hz)  # the slow-past channels
    forward = get_kind(cfg.kind).role == "forward"
    windows = (forward_windows if forward else centered_windows)(x, T)
    return torch.cat([model(windows[i : i + chunk]) for i in range(0, len(windows), chunk)])


# ---------------------------------------------------------------- checkpoints


@dataclass(frozen=True)
class CheckpointMeta:
    """Everything needed to use a trained model and trace it back to its data."""

    config: ModelConfig  # architecture, rebuilt on load
    joint_names: tuple[str, ...]  # column order of inputs and outputs
    arm_fingerprint: str  # shared.robot_description ArmDescription.fingerprint()
    dataset_fingerprint: str  # shared.dataset Dataset.fingerprint() of the training data
    train_mse: float  # rad^2, final, on training windows
    test_mse: float  # rad^2, final, on windows of held-out trajectories
    iterations: int  # optimiser steps taken
    rate_hz: float = 100.0  # sample rate the windows assume
    robot_model: str = ""  # human-readable robot name
    dataset_path: str = ""  # where the training data was (informational)
    baseline_test_mse: float = float("nan")  # rad^2 of "output = input" on the same test set
    test_trajectories: tuple[str, ...] = ()  # held-out trajectory ids (split by trajectory)
    parameters: int = 0  # trainable parameter count
    # rad^2 per joint on the same test windows (the fit check's promise, fit_check.py); ()
    # in checkpoints written before it, which then have test_mse for every joint
    test_mse_per_joint: tuple[float, ...] = ()
    normalisation: Normalisation | None = None  # filled from the model by save_checkpoint
    # Set on an adapted model (services/inference/adapt.py): the nominal checkpoint it started
    # from (path, dataset and test MSE), the method and its chosen setting; str -> str
    adapted_from: dict = field(default_factory=dict)
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    torch_version: str = str(torch.__version__)


def save_checkpoint(path: str | Path, model: _WindowModel, meta: CheckpointMeta) -> Path:
    """Write weights + meta atomically (tmp file in the same directory, then os.replace), so a
    reader never sees half a checkpoint. Raises DiskFull (one line) before writing when the
    disk cannot hold it, and removes this checkpoint's temporaries left by a killed save."""
    path = Path(path)
    if meta.config != model.config:
        raise ValueError(f"meta.config {meta.config} does not match the model's {model.config}")
    if len(meta.joint_names) != model.config.joints:
        raise ValueError(
            f"{len(meta.joint_names)} joint names for a {model.config.joints}-joint model"
        )
    meta = dataclasses.replace(meta, normalisation=model.normalisation())
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "meta": _meta_to_dict(meta),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    # a save killed mid-write (kill -9) leaves <name>.XXXX.tmp: this one replaces it
    clean_temporaries(path.parent, f"{path.name}.*.tmp")
    size = sum(t.numel() * t.element_size() for t in payload["state_dict"].values())
    ensure_free_space(path.parent, 2 * size + 1024 * 1024, f"saving checkpoint {path}")
    atomic_write(path, lambda f: torch.save(payload, f))
    return path


def load_checkpoint(
    path: str | Path, expect_arm_fingerprint: str | None = None
) -> tuple[_WindowModel, CheckpointMeta]:
    """Rebuild the model (in eval mode) and its meta. Raises CheckpointError for a missing,
    corrupted or unknown-version file, or (with `expect_arm_fingerprint`) another robot's."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several unrelated types for a damaged file
        raise CheckpointError(f"checkpoint {path} is corrupted or not a torch file: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a flextrack checkpoint (no '{CHECKPOINT_FORMAT}')")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has version {payload.get('version')!r}; "
            f"this code reads version {CHECKPOINT_VERSION}"
        )
    try:
        meta = _meta_from_dict(payload["meta"])
        model = build_model(meta.config)
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path} is damaged: {e}") from e
    if expect_arm_fingerprint is not None and meta.arm_fingerprint != expect_arm_fingerprint:
        raise CheckpointError(
            f"checkpoint {path} was trained for robot {meta.robot_model!r} with arm fingerprint "
            f"{meta.arm_fingerprint}, but this robot's fingerprint is {expect_arm_fingerprint} "
            f"(joints {meta.joint_names}); retrain on data from this robot"
        )
    model.eval()
    return model, meta


def _meta_to_dict(meta: CheckpointMeta) -> dict:
    d = asdict(meta)
    d["joint_names"] = list(meta.joint_names)
    d["test_trajectories"] = list(meta.test_trajectories)
    d["test_mse_per_joint"] = list(meta.test_mse_per_joint)
    return d


def _meta_from_dict(d: dict) -> CheckpointMeta:
    d = dict(d)
    d["config"] = ModelConfig(**d["config"])  # lists -> tuples in its __post_init__
    n = d.get("normalisation")
    d["normalisation"] = None if n is None else Normalisation(**{k: tuple(v) for k, v in n.items()})
    d["joint_names"] = tuple(d["joint_names"])
    d["test_trajectories"] = tuple(d.get("test_trajectories", ()))
    d["test_mse_per_joint"] = tuple(float(x) for x in d.get("test_mse_per_joint", ()))
    return CheckpointMeta(**d)
