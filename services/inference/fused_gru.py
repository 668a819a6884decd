"""A GRU with a hand-written backward pass: the training and ILC hot path.

torch's CPU `nn.GRU` records ~10 autograd nodes per cell step and its backward replays them
one by one: at batch 256, hidden 16, T = 50 most of a training iteration is that per-op
overhead, not arithmetic. Here the cells of several recurrences advance together as one stack
(`GruStackFn`), so each op covers all of them:

- stacked layers (unidirectional): a wavefront. At wave s, layer l computes time s - l from
  layer l-1's output at that time, which the previous wave produced; T + L - 1 waves instead
  of T * L cell steps.
- the two directions of a bidirectional layer: side by side over the same T steps, the
  backward direction on time-reversed inputs.

A wave is six fused ops (baddbmm, add, sigmoid, addcmul, tanh, lerp; plus one baddbmm for the
upper layers' inputs). The backward pass uses that, with the activations fixed, one cell
step's backward is elementwise apart from W_hh^T: each wave of the reverse loop is ten
elementwise ops on arrays that fit the cache (`_cell_backward`) and one or two baddbmm.
Weight gradients are then single matmuls over all steps. Without gradients (evaluation) the
forward pass keeps only the states (`_stack`).

Layout: feature-major, (..., features, B), so the r, z, n gates of a cell are row blocks of
W_hh @ h (no op works on a column slice, measured ~3x slower per op at these sizes) and a
layer's input projection for all steps is one matmul.

Same maths as `torch.nn.GRU` (gate order r, z, n; n = tanh(W_in x + b_in + r * (W_hn h + b_hn));
h' = (1 - z) * n + z * h) and the same parameters (`weight_ih_l{k}` ... of the module), so
checkpoints do not change; tests/test_fused_gru.py checks outputs and every gradient against
the module. Dropout between layers is applied as in nn.GRU (each layer's input but the first's,
training only), drawn with `rand_like` (see `dropout`), so masks differ from nn.GRU's draws.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

_N, _R, _Z = 0, 1, 2  # row blocks of the permuted recurrent weights (see _cell_backward)


class GruStackFn(torch.autograd.Function):
    """S GRU cells advanced together, h0 = 0.

    gi0 (S0, 3H, T, B): input projections of the stacks fed from outside (W_ih x + b_ih +
    [b_hr, b_hz, 0]: the r and z parts of b_hh folded in). w_hh (S, 3H, H), b_hn (S, H).
    `feed` False: S0 = S independent stacks, stack k at wave s computes time s; returns all
    states (T, S, H, B). `feed` True: a layer stack, S0 = 1; stack l > 0 is fed the output of
    stack l-1 (times the dropout mask `masks` (T + S - 1, S - 1, H, B) at that wave, if given)
    through w_up (S-1, 3H, H), b_up (S-1, 3H); returns the top stack's states (T, H, B)."""

    @staticmethod
    def forward(ctx, gi0, w_hh, b_hn, w_up, b_up, masks, feed: bool):
        save = ctx.needs_input_grad[0] or any(ctx.needs_input_grad[1:5])
        out, saved = _stack_forward(gi0, w_hh, b_hn, w_up, b_up, masks, feed, save)
        if save:
            ctx.save_for_backward(*saved)
            ctx.feed, ctx.T = feed, gi0.shape[2]
        return out

    @staticmethod
    def backward(ctx, d_out):
        w_hh, w_up, masks, states, acts, ghs, inp = ctx.saved_tensors
        feed, T = ctx.feed, ctx.T
        W, S, H3, B = acts.shape
        H = H3 // 3
        D = acts.new_empty(W, S, 4, H, B)  # dL/d(gh_n, pre r, pre z, pre n) per wave, stack
        # recurrent weights with row blocks n, r, z: matches D's first three blocks
        w_p = torch.cat([w_hh[:, 2 * H :], w_hh[:, : 2 * H]], 1).transpose(1, 2)
        w_in = w_up.transpose(1, 2) if feed else None
        d_out = d_out.contiguous()
        if feed:
            live = d_out.abs().sum((1, 2)).ne(0).tolist()  # time steps whose output is used
        dh = states.new_zeros(S, H, B)
        zd, tmp = torch.empty_like(dh), torch.empty_like(dh)  # per-wave scratch
        # every wave's views, made in one call per array: a view costs ~2 us, as much as an op
        cell = (
            *_waves(acts, (0, H), (H, 2 * H), (2 * H, H3)),  # r, z, n
            _waves(ghs, (2 * H, H3))[0],  # W_hn h + b_hn
            states.unbind(0),  # h_prev of wave s: states[s]
            *(D[:, :, i].unbind(0) for i in range(4)),
        )
        d_nrz = D[:, :, :3].reshape(W, S, H3, B).unbind(0)  # for W_hh^T
        d_rzn = D[:, :, 1:].reshape(W, S, H3, B).unbind(0)  # for the input weights
        for s in range(W - 1, -1, -1):
            lo, hi = (max(0, s - T + 1), min(S, s + 1)) if feed else (0, S)
            if feed:
                t = s - S + 1
                if t >= 0 and live[t]:
                    dh[S - 1] += d_out[t]
            else:
                dh += d_out[s]
            full = lo == 0 and hi == S
            args = [c[s] for c in cell] + [dh, zd, tmp]
            if not full:  # the wavefront's first and last waves: slice
                args = [a[lo:hi] for a in args]
            _cell_backward(*args)
            nxt = torch.empty_like(dh) if full else torch.zeros_like(dh)
            # dL/dh_prev = z dL/dh + W_hh^T dL/d(W_hh h)
            if full:
                torch.baddbmm(zd, w_p, d_nrz[s], out=nxt)
            else:
                torch.baddbmm(args[-2], w_p[lo:hi], d_nrz[s][lo:hi], out=nxt[lo:hi])
            a = max(lo, 1)
            if feed and a < hi:  # into the states that fed layers a..hi-1 at this wave
                d_in = torch.bmm(w_in[a - 1 : hi - 1], d_rzn[s][a:hi])
                if masks is None:
                    nxt[a - 1 : hi - 1] += d_in
                else:
                    nxt[a - 1 : hi - 1].addcmul_(masks[s, a - 1 : hi - 1], d_in)
            dh = nxt
        return (*_grads(ctx, D, states, inp, T), None, None)


def _waves(x: Tensor, *rows: tuple[int, int]) -> list[tuple[Tensor, ...]]:
    """Per row block (lo, hi) of x (W, S, rows, B), the views of every wave."""
    return [x[:, :, lo:hi].unbind(0) for lo, hi in rows]


def _stack_forward(gi0, w_hh, b_hn, w_up, b_up, masks, feed: bool, save: bool) -> tuple:
    """`GruStackFn`'s forward pass: (output, tensors for its backward or None). Without `save`
    (no gradient wanted: evaluation, inference) only the states are kept, not every wave's
    activations: at the evaluation batch those are tens of MB, which cost ~2x the time."""
    H3, T, B = gi0.shape[1:]
    S, H, H2 = w_hh.shape[0], H3 // 3, 2 * H3 // 3
    W = T + S - 1 if feed else T
    states = gi0.new_zeros(W + 1, S, H, B)  # states[s + 1]: after wave s
    acts = gi0.new_empty(W if save else 1, S, H3, B)  # r, z (sigmoid), n (tanh)
    ghs = gi0.new_empty(W if save else 1, S, H3, B)  # W_hh h + [0, 0, b_hn]
    inp = gi0.new_empty(W, S - 1, H, B) if feed and masks is not None else None
    G = gi0.new_empty(S, H3, B)  # this wave's input projections (feed mode)
    b_gh = torch.cat([torch.zeros(S, H2, dtype=b_hn.dtype), b_hn], 1)[:, :, None]
    b_gh = b_gh.expand(S, H3, B).contiguous()  # addmm copies a contiguous bias fastest
    b_in = b_up[:, :, None].expand(S - 1, H3, B).contiguous() if feed else None
    # every wave's views, made in one call per array: a view costs ~2 us, as much as an op
    h_all = states.unbind(0)
    gh_all, gh_rz, gh_n = ghs.unbind(0), *_waves(ghs, (0, H2), (H2, H3))
    act_all, a_rz, a_r, a_z, a_n = acts.unbind(0), *_waves(acts, (0, H2), (0, H), (H, H2), (H2, H3))
    if feed:
        g_rz, g_n = (G[:, :H2],) * W, (G[:, H2:],) * W
    else:
        g_rz, g_n = gi0[:, :H2].unbind(2), gi0[:, H2:].unbind(2)  # gi0: (S, 3H, T, B)
    for s in range(W):
        lo, hi = (max(0, s - T + 1), min(S, s + 1)) if feed else (0, S)
        k = s if save else 0
        if feed:
            if lo == 0:
                G[0].copy_(gi0[0, :, s])
            a = max(lo, 1)
            if a < hi:  # layers a..hi-1 take the states of layers a-1..hi-2
                x = h_all[s][a - 1 : hi - 1]
                if inp is not None:
                    x = torch.mul(masks[s, a - 1 : hi - 1], x, out=inp[s, a - 1 : hi - 1])
                torch.baddbmm(b_in[a - 1 : hi - 1], w_up[a - 1 : hi - 1], x, out=G[a:hi])
        v = [h_all[s], h_all[s + 1], gh_all[k], gh_rz[k], gh_n[k], act_all[k], a_rz[k], a_r[k],
             a_z[k], a_n[k], g_rz[s], g_n[s], b_gh, w_hh]  # fmt: skip
        if not (lo == 0 and hi == S):  # the wavefront's first and last waves: slice
            v = [t[lo:hi] for t in v]
        h, h_new, gh, gh_rz_s, gh_n_s, _, rz, r, z, n, gi_rz, gi_n, bias, w = v
        torch.baddbmm(bias, w, h, out=gh)
        torch.add(gi_rz, gh_rz_s, out=rz)
        rz.sigmoid_()
        torch.addcmul(gi_n, r, gh_n_s, out=n)
        n.tanh_()
        torch.lerp(n, h, z, out=h_new)  # n + z (h - n)
    out = states[S : S + T, S - 1].clone() if feed else states[1:].clone()
    return out, (w_hh, w_up, masks, states, acts, ghs, inp) if save else None


def _cell_backward(
    r: Tensor, z: Tensor, n: Tensor, gh_n: Tensor, h_prev: Tensor, d_n: Tensor, d_r: Tensor,
    d_z: Tensor, d_in: Tensor, dh: Tensor, zd: Tensor, tmp: Tensor,
) -> None:  # fmt: skip
    """One wave of cell steps backwards: from dL/dh (S', H, B) write d_n = dL/d(W_hn h + b_hn),
    d_r, d_z, d_in = dL/d(pre r, pre z, pre n) (D's blocks: the first three are the gradient
    of W_hh h with rows n, r, z, the last three that of the input projection with rows r, z,
    n), and zd = z dL/dh, the direct part of dL/dh_prev.

    With h = n + z (h_prev - n), n = tanh(pre_n), pre_n = gi_n + r gh_n, r, z = sigmoid(.):
    pre_n: (1 - z)(1 - n^2);  gh_n: that * r;  pre_r: that * gh_n (1 - r);
    pre_z: (h_prev - n) z (1 - z). Formed per wave, on arrays that fit the cache: the same
    products over all waves at once (one op each) are larger than the cache and cost their
    memory traffic, measured ~2x the whole reverse loop."""
    torch.mul(z, dh, out=zd)
    torch.addcmul(dh, z, dh, value=-1.0, out=tmp)  # (1 - z) dL/dh
    torch.addcmul(tmp, tmp, torch.mul(n, n, out=d_in), value=-1.0, out=d_in)  # .. (1 - n^2)
    torch.mul(d_in, r, out=d_n)
    torch.addcmul(d_n, d_n, r, value=-1.0, out=d_r)  # d_n (1 - r)
    d_r.mul_(gh_n)
    torch.sub(h_prev, n, out=d_z)
    d_z.mul_(torch.addcmul(zd, z, zd, value=-1.0, out=tmp))  # z (1 - z) dL/dh


def _grads(ctx, D: Tensor, states: Tensor, inp: Tensor | None, T: int) -> tuple:
    """Gradients of gi0, w_hh, b_hn, w_up, b_up from the per-wave D (W, S, 4, H, B): one
    batched matmul over the time steps per stack (no copies), then a sum."""
    S, _, H, B = D.shape[1:]
    feed = ctx.feed
    # stack k is active at waves k .. k+T-1 (feed) or 0 .. T-1; D elsewhere is not written
    spans = [slice(k, k + T) if feed else slice(0, T) for k in range(S)]
    g_gi = g_hh = g_hn = g_up = g_bup = None
    if ctx.needs_input_grad[0]:
        if feed:
            g_gi = D[:T, 0, 1:4].reshape(1, T, 3 * H, B).permute(0, 2, 1, 3)
        else:
            g_gi = D[:, :, 1:4].reshape(T, S, 3 * H, B).permute(1, 2, 0, 3)
    if ctx.needs_input_grad[1]:
        g = [torch.bmm(D[sp, k, :3].reshape(T, 3 * H, B), states[sp, k].transpose(1, 2)).sum(0)
             for k, sp in enumerate(spans)]  # fmt: skip
        g_hh = torch.stack(g).view(S, 3, H, H)[:, [_R, _Z, _N]].reshape(S, 3 * H, H)
    if ctx.needs_input_grad[2]:
        g_hn = torch.stack([D[sp, k, _N].sum((0, 2)) for k, sp in enumerate(spans)])
    if feed and S > 1 and (ctx.needs_input_grad[3] or ctx.needs_input_grad[4]):
        ups, bups = [], []
        for k in range(1, S):
            sp = spans[k]
            x = inp[sp, k - 1] if inp is not None else states[sp, k - 1]
            d = D[sp, k, 1:4].reshape(T, 3 * H, B)
            ups.append(torch.bmm(d, x.transpose(1, 2)).sum(0))
            bups.append(d.sum((0, 2)))
        g_up, g_bup = torch.stack(ups), torch.stack(bups)
    return g_gi, g_hh, g_hn, g_up, g_bup


def dropout(x: Tensor, p: float) -> Tensor:
    """Inverted dropout, as `F.dropout(x, p, training=True)`, with the mask from `rand_like`:
    torch's CPU `bernoulli_` draws one number at a time (measured 2.7 ms for the 16 x 50 x 256
    activations of one layer, 4x `rand_like`), which made dropout ~15 % of a training
    iteration of the forward model."""
    return x * _mask(x, p)


_BITS = 16  # uniform random bits per draw of `_mask`'s p = 0.5 path
_SHIFTS = torch.arange(_BITS, dtype=torch.int32)


def _mask(like: Tensor, p: float) -> Tensor:
    """Keep mask (0 or 1 / (1 - p), shaped and typed like `like`) from torch's global
    generator. For p = 0.5 (the paper's forward model) every element is one random bit, 16
    bits per draw of `randint(0, 2**16)` (exactly uniform, a power-of-two range): 3.4x faster
    than `rand_like` (measured 1.3 vs 4.5 ms for the forward model's 53 x 3 x 16 x 256 masks,
    7 % of a training iteration); the same Bernoulli(0.5) distribution, other draws."""
    n = like.numel()
    if p != 0.5 or n % _BITS:
        return torch.rand_like(like).ge_(p).to(like.dtype).mul_(1.0 / (1.0 - p))
    r = torch.randint(0, 1 << _BITS, (n // _BITS, 1), dtype=torch.int32)
    bits = (r >> _SHIFTS).bitwise_and_(1)  # (n // 16, 16): bit k of each draw
    return bits.to(like.dtype).mul_(2.0).view(like.shape)


def _params(gru: nn.GRU, name: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(W_ih, W_hh, b_ih + [b_hr, b_hz, 0], b_hn) of one layer direction, e.g. name "l0"."""
    w_ih, w_hh, b_ih, b_hh = (getattr(gru, f"{k}_{name}") for k in
                              ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))  # fmt: skip
    H2 = 2 * w_hh.shape[1]
    return w_ih, w_hh, torch.cat([b_ih[:H2] + b_hh[:H2], b_ih[H2:]]), b_hh[H2:]


def _project(y: Tensor, w_ih: Tensor, bias: Tensor) -> Tensor:
    """Input projections of every step: y (D, T, B) -> (3H, T, B), one matmul."""
    D, T, B = y.shape
    return torch.addmm(bias[:, None], w_ih, y.reshape(D, T * B)).view(-1, T, B)


def _stack(gi0, w_hh, b_hn, w_up, b_up, masks, feed: bool) -> Tensor:
    """`GruStackFn.apply`, or its forward pass alone when no gradient can be wanted (under
    no_grad an autograd.Function still reports its inputs as needing gradients, so it would
    keep every wave's activations)."""
    args = (gi0, w_hh, b_hn, w_up, b_up)
    if torch.is_grad_enabled() and any(a.requires_grad for a in args):
        return GruStackFn.apply(*args, masks, feed)
    return _stack_forward(*args, masks, feed, False)[0]


def gru_sequence(gru: nn.GRU, x: Tensor) -> Tensor:
    """`gru(x)[0]` for a batch-first `nn.GRU` without initial state, with `GruStackFn`:
    x (B, T, D) -> outputs (B, T, H * directions), the module's own parameters and dropout."""
    if not (gru.batch_first and gru.bias) or gru.proj_size:
        raise ValueError("gru_sequence needs a batch-first nn.GRU with biases, no projection")
    L, p = gru.num_layers, gru.dropout if gru.training else 0.0
    y = x.permute(2, 1, 0)  # (D, T, B): one matmul projects every step
    B, T = x.shape[0], x.shape[1]
    if not gru.bidirectional:
        layers = [_params(gru, f"l{k}") for k in range(L)]
        gi0 = _project(y, layers[0][0], layers[0][2])[None]
        w_hh = torch.stack([lay[1] for lay in layers])
        b_hn = torch.stack([lay[3] for lay in layers])
        w_up = torch.stack([lay[0] for lay in layers[1:]]) if L > 1 else w_hh[:0]
        b_up = torch.stack([lay[2] for lay in layers[1:]]) if L > 1 else b_hn[:0].repeat(1, 3)
        masks = None
        if p > 0 and L > 1:
            masks = _mask(x.new_empty(T + L - 1, L - 1, gru.hidden_size, B), p)
        out = _stack(gi0, w_hh, b_hn, w_up, b_up, masks, True)  # (T, H, B)
        return out.permute(2, 0, 1)
    for k in range(L):
        if k > 0 and p > 0:
            y = dropout(y, p)
        f, b = _params(gru, f"l{k}"), _params(gru, f"l{k}_reverse")
        # both directions' projections in one batched matmul, the backward direction's on
        # the time-reversed input: flipping the D input rows is cheaper than the 3H output rows
        ys = torch.stack([y, y.flip(1)]).view(2, y.shape[0], T * B)
        w_ih, bias = torch.stack([f[0], b[0]]), torch.stack([f[2], b[2]])[:, :, None]
        gi0 = torch.baddbmm(bias, w_ih, ys).view(2, -1, T, B)
        w_hh, b_hn = torch.stack([f[1], b[1]]), torch.stack([f[3], b[3]])
        out = _stack(gi0, w_hh, b_hn, w_hh[:0], b_hn[:0], None, False)  # (T, 2, H, B)
        y = torch.cat([out[:, 0], out[:, 1].flip(0)], 1).permute(1, 0, 2)  # (2H, T, B)
    return y.permute(2, 1, 0)
