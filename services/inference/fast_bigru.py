"""A numpy evaluator of the inverse model for ONE window: the streaming filter's hot path.

torch's GRU costs ~9 us per cell step at batch 1 (dispatch overhead, not arithmetic): a
2-layer bidirectional GRU over T = 50 is 200 steps, ~2 ms per sample. Here both directions of
a layer advance together (block-diagonal recurrent weights, one small matmul per step), which
halves the steps and removes the dispatch cost, about 2x faster.

It reimplements `InverseBiGRU.forward` (normalisation, residual anchor, GRU, head), so it is
only used after `build()` has checked it against the torch model on random windows; if the
model class changes and they disagree, `build()` returns None and the caller keeps torch.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

log = logging.getLogger("flextrack.inference.fast")


class _Layer:
    """One bidirectional GRU layer, both directions fused. Gate layout of the fused vectors:
    [r_f, r_b, z_f, z_b, n_f, n_b], each H wide (torch's per-direction order is r, z, n)."""

    def __init__(self, sd: dict[str, np.ndarray], layer: int, H: int) -> None:
        f = [sd[f"{k}_l{layer}"] for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
        b = [sd[f"{k}_l{layer}_reverse"] for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
        self.H = H
        self.Wf, self.bf = f[0].T.copy(), f[2]
        self.Wb, self.bb = b[0].T.copy(), b[2]
        Whh = np.zeros((6 * H, 2 * H))
        for g in range(3):
            Whh[2 * g * H : (2 * g + 1) * H, :H] = f[1][g * H : (g + 1) * H]
            Whh[(2 * g + 1) * H : (2 * g + 2) * H, H:] = b[1][g * H : (g + 1) * H]
        # sigmoid(x) = 0.5 + 0.5 tanh(x / 2): halve the r and z rows once, here, so each step
        # needs one tanh for both gates; their recurrent biases fold into the input part.
        bhh = self._interleave(f[3], b[3])
        scale = np.ones(6 * H)
        scale[: 4 * H] = 0.5
        self.WhhT = (Whh * scale[:, None]).T.copy()
        self.bias_rz = scale[: 4 * H] * bhh[: 4 * H]
        self.bhn = bhh[4 * H :]
        self.scale = scale

    def _interleave(self, a: np.ndarray, c: np.ndarray) -> np.ndarray:
        H = self.H
        return np.concatenate(
            [a[..., :H], c[..., :H], a[..., H : 2 * H], c[..., H : 2 * H], a[..., 2 * H :],
             c[..., 2 * H :]], axis=-1,
        )  # fmt: skip

    def run(self, x: np.ndarray, sequence: bool) -> np.ndarray:
        """x (T, D) -> (T, 2H) outputs, or (2H,) final states [h_f(T-1), h_b(0)]."""
        T, H = x.shape[0], self.H
        gi_all = self._interleave(x @ self.Wf + self.bf, (x @ self.Wb + self.bb)[::-1])
        gi_all *= self.scale
        gi_all[:, : 4 * H] += self.bias_rz
        h = np.zeros(2 * H)
        hs = np.empty((T, 2 * H)) if sequence else None
        W, bhn, H2, H4 = self.WhhT, self.bhn, 2 * H, 4 * H
        for k in range(T):  # forward direction at step k, backward direction at T-1-k
            gh = h @ W
            gi = gi_all[k]
            t = np.tanh(gi[:H4] + gh[:H4])  # [r, z] = 0.5 + 0.5 t
            m = gh[H4:] + bhn
            n = np.tanh(gi[H4:] + 0.5 * (m + t[:H2] * m))
            h = n + (0.5 + 0.5 * t[H2:]) * (h - n)
            if hs is not None:
                hs[k] = h
        if hs is None:
            return h
        return np.concatenate([hs[:, :H], hs[::-1, H:]], axis=1)


class FastBiGRUWindow:
    """q_f(t) from one centred window (T, J) rad, in float64 numpy."""

    def __init__(self, model: torch.nn.Module) -> None:
        gru = model.gru
        if not (gru.bidirectional and gru.batch_first and gru.bias):
            raise ValueError("needs a batch-first bidirectional GRU with biases")
        sd = {k: v.detach().double().cpu().numpy() for k, v in gru.state_dict().items()}
        self.layers = [_Layer(sd, i, gru.hidden_size) for i in range(gru.num_layers)]
        buf = {k: v.detach().double().cpu().numpy() for k, v in model.named_buffers()}
        self.in_mean, self.in_std = buf["in_mean"], buf["in_std"]
        self.rel_std, self.out_mean, self.out_std = buf["rel_std"], buf["out_mean"], buf["out_std"]
        self.anchor = model.anchor_index()
        self.residual = bool(model.config.residual)
        self.head_W = model.head.weight.detach().double().numpy().T.copy()
        self.head_b = model.head.bias.detach().double().numpy()
        skip = getattr(model, "skip", None)  # the linear FIR term over the relative window
        self.skip_W = None if skip is None else skip.weight.detach().double().numpy().T.copy()
        self.skip_b = None if skip is None else skip.bias.detach().double().numpy()

    def __call__(self, window: np.ndarray) -> np.ndarray:
        a = window[self.anchor]
        relative = (window - a) / self.rel_std
        x = np.concatenate([(window - self.in_mean) / self.in_std, relative], axis=1)
        for i, layer in enumerate(self.layers):
            x = layer.run(x, sequence=i < len(self.layers) - 1)
        y = x @ self.head_W + self.head_b
        if self.skip_W is not None:
            y = y + relative.reshape(-1) @ self.skip_W + self.skip_b
        offset = a if self.residual else 0.0
        return offset + self.out_mean + self.out_std * y

    @classmethod
    def build(cls, model: torch.nn.Module, tol: float = 1e-5) -> FastBiGRUWindow | None:
        """The fast evaluator if it reproduces `model` to `tol` rad on random windows around
        the model's input range, else None (logged)."""
        try:
            fast = cls(model)
            T, J = model.config.window, model.config.joints
            rng = np.random.default_rng(0)
            mean = fast.in_mean
            windows = mean + fast.in_std * rng.normal(size=(4, T, J))
            with torch.inference_mode():
                ref = model(torch.as_tensor(windows, dtype=next(model.parameters()).dtype))
            err = max(
                float(np.abs(fast(w) - r).max())
                for w, r in zip(windows, ref.double().numpy(), strict=True)
            )
        except (AttributeError, KeyError, ValueError, RuntimeError) as exc:
            log.info("fast BiGRU path unavailable (%s): using torch", exc)
            return None
        if err > tol:
            log.warning("fast BiGRU path disagrees with the model by %.2e rad: using torch", err)
            return None
        return fast
