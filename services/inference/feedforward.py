"""The BRNN feedforward q_f = BRNN(q_d) (paper Sec. III-C, eq. brnn): whole trajectory and
streaming.

The inverse model maps the centred window q_d(t - T//2 .. t - T//2 + T - 1) to q_f(t)
(T = 50: q_d(t-25 .. t+24)), so q_f(t) needs L = T - 1 - T//2 future samples (24, the paper's
0.24 s lookahead at 100 Hz).

Edges (both functions): samples before the first and after the last are the first/last sample
repeated (`models.centered_windows`), i.e. the arm is taken to be at rest before the trajectory
starts and after it ends, which is how every trajectory here starts and ends (and how a
teleoperated stream starts, from a standing arm). So the first T//2 and last L outputs see
padded windows; no output is dropped and q_f has the length of q_d.

    q_f = brnn_filter(model, q_d)                    # (N, J) rad -> (N, J) rad, one batch
    f = StreamingFilter(model)
    for t, q in enumerate(q_d):
        for index, q_f_t in f.push(t, q, end=(t == len(q_d) - 1)):
            ...                                      # q_f(index), index = t - L (or the tail)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.inference.fast_bigru import FastBiGRUWindow
from services.inference.kind_registry import role_of
from services.inference.memory import MemoryBank
from services.inference.models import centered_windows


def _check_inverse(model: torch.nn.Module) -> tuple[int, int]:
    cfg = getattr(model, "config", None)
    if role_of(model) != "inverse":
        raise ValueError(f"the filter needs an inverse model ('inverse', 'linear', ...), got {cfg}")
    return int(cfg.window), int(cfg.joints)


def _dtype(model: torch.nn.Module) -> torch.dtype:
    return next(model.parameters()).dtype


def brnn_filter(model: torch.nn.Module, q_d: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """q_f = BRNN(q_d): all N centred windows through the inverse model in one batched call
    (chunked only to bound memory). q_d (N, J) rad, N >= 1 -> q_f (N, J) rad."""
    T, J = _check_inverse(model)
    q = np.asarray(q_d, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != J or q.shape[0] < 1:
        raise ValueError(f"desired trajectory must be (N >= 1, J={J}) rad, got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("desired trajectory contains NaN or inf")
    x = model.config.model_input(q)  # with its slow-past channels
    with torch.inference_mode():
        w = centered_windows(torch.as_tensor(x, dtype=_dtype(model)), T)
        out = torch.cat([model(w[i : i + chunk]) for i in range(0, len(w), chunk)])
    return out.double().numpy()


@dataclass
class StreamStats:
    """Counters of one StreamingFilter, for logs and the service's info."""

    received: int = 0  # samples pushed
    emitted: int = 0  # q_f outputs produced
    filled: int = 0  # missing samples filled by interpolation across a gap
    restarts: int = 0  # streams restarted after a gap longer than max_gap
    dropped: int = 0  # duplicate or out-of-order samples ignored


class StreamingFilter:
    """Real-time BRNN: push q_d(t) one sample at a time, get q_f(t - L) back as soon as the L
    future samples it needs have arrived. Output equals `brnn_filter` on the whole stream.

    - start: the first sample fills the window's past (edge padding), so the first output,
      q_f(start), appears when sample start + L arrives;
    - gap (seq jumps by g > 1): g - 1 <= max_gap missing samples are filled by linear
      interpolation between the two received neighbours (a smooth setpoint stream stays
      smooth) and their outputs are emitted at once; a longer gap ends the stream (its tail is
      flushed with edge padding) and starts a new one at the new sample;
    - end: `push(..., end=True)` or `finish()` flushes the last L outputs with edge padding;
      the next sample starts a new stream;
    - reset(): forget everything (no flush); duplicates / older seq numbers are ignored.
    One output is one batch-1 window through `FastBiGRUWindow` (compiled, checked against the
    model at construction, or a prebuilt one passed as `fast`; `fast=False` or a mismatch
    uses torch); several at once (a gap, a flush) go through torch as one batch."""

    def __init__(
        self,
        model: torch.nn.Module,
        max_gap: int | None = None,
        fast: bool | FastBiGRUWindow = True,
    ) -> None:
        self.T, self.J = _check_inverse(model)
        self.model = model
        cfg = model.config
        # the slow past costs no delay in a stream: one multiply-add per sample and channel
        self._memory = MemoryBank(cfg.memory_s, cfg.rate_hz, self.J)
        self.lookahead = self.T - 1 - self.T // 2  # L future samples per output
        self.max_gap = self.lookahead if max_gap is None else int(max_gap)
        self._dtype = _dtype(model)
        if isinstance(fast, FastBiGRUWindow):  # built once per model and shared (stateless)
            self._fast: FastBiGRUWindow | None = fast
        else:
            self._fast = FastBiGRUWindow.build(model) if fast else None
        self.stats = StreamStats()
        self.reset()

    def reset(self) -> None:
        """Drop the current stream; the next push starts a new one (its start edge-padded)."""
        self._window: np.ndarray | None = None  # (T, D): samples t-T+1 .. t, padded
        self._memory.reset()
        self._start = 0  # index of the stream's first sample
        self._last = -1  # index of the newest received sample
        self._t = -1  # index of the newest window sample (> _last while flushing)

    @property
    def active(self) -> bool:
        """A stream is in progress (started and not ended)."""
        return self._window is not None

    @property
    def last_index(self) -> int:
        return self._last

    @property
    def uses_fast_path(self) -> bool:
        return self._fast is not None

    def push(self, index: int, q_d: np.ndarray, end: bool = False) -> list[tuple[int, np.ndarray]]:
        """Add q_d(index) (J,) rad; returns [(i, q_f(i))] for every output now complete, in
        order (usually one: i = index - L; none during the first L samples)."""
        x = np.asarray(q_d, dtype=np.float64)
        if x.shape != (self.J,) or not np.all(np.isfinite(x)):
            raise ValueError(f"q_d must be {self.J} finite joint angles (rad), got {q_d!r}")
        index = int(index)
        self.stats.received += 1
        pending: list[tuple[int, np.ndarray]] = []
        if self._window is None:
            self._begin(index, x, pending)
        elif index <= self._last:
            self.stats.dropped += 1
            return []
        else:
            missing = index - self._last - 1
            if missing > self.max_gap:
                self._flush(pending)
                self.stats.restarts += 1
                self._begin(index, x, pending)
            else:
                prev = self._window[-1, : self.J].copy()
                for k in range(1, missing + 1):
                    self._advance(prev + (x - prev) * (k / (missing + 1)), pending, real=True)
                self.stats.filled += missing
                self._advance(x, pending, real=True)
        if end:
            self._flush(pending)
        return self._evaluate(pending)

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """End the stream: the remaining L outputs, windows padded with the last sample."""
        pending: list[tuple[int, np.ndarray]] = []
        self._flush(pending)
        return self._evaluate(pending)

    # internals ----------------------------------------------------------------------------
    def _begin(self, index: int, x: np.ndarray, pending: list) -> None:
        self._memory.reset()
        first = self._memory.push(x)
        self._memory.reset()
        self._window = np.tile(first, (self.T, 1))  # the past: at rest at the first sample
        self._start = index
        self._t = self._last = index - 1
        self._advance(x, pending, real=True)

    def _advance(self, x: np.ndarray, pending: list, real: bool) -> None:
        w = self._window
        w[:-1] = w[1:]
        # a real sample moves the slow past on; the flush's edge padding repeats the last row
        w[-1] = self._memory.push(x) if real else w[-2]
        self._t += 1
        if real:
            self._last = self._t
        s = self._t - self.lookahead
        if self._start <= s <= self._last:
            pending.append((s, w.copy()))

    def _flush(self, pending: list) -> None:
        if self._window is None:
            return
        for _ in range(self.lookahead):
            self._advance(self._window[-1], pending, real=False)
        self.reset()

    def _evaluate(self, pending: list) -> list[tuple[int, np.ndarray]]:
        if not pending:
            return []
        if len(pending) == 1 and self._fast is not None:
            self.stats.emitted += 1
            return [(pending[0][0], self._fast(pending[0][1]))]
        batch = torch.as_tensor(np.stack([w for _, w in pending]), dtype=self._dtype)
        with torch.inference_mode():
            out = self.model(batch).double().numpy()
        self.stats.emitted += len(pending)
        return [(s, out[i]) for i, (s, _) in enumerate(pending)]
