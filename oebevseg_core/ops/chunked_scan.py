"""The selective scan's pure-PyTorch chunked algorithm (``selective_scan``'s path where the
C++ kernels cannot be built, and on CUDA without mamba_ssm).

``_ChunkedScan`` is a two-level blocked scan. The sequence is cut into chunks of ``chunk``
steps; a loop over the steps of a chunk runs all
chunks at once from a zero state, a short loop over chunks carries the true start state of
each chunk, and a second pass over the steps produces the outputs. The custom backward
recomputes the states chunk group by chunk group instead of keeping the (b, d, l, n) state
from the forward pass. Decays are only ever multiplied (never exp of a difference of
cumulative sums, which overflows at real step sizes), and the state is float32 even under
autocast.

Internally everything is token-major with the channel axis innermost: inputs become
step-major (T, b, chunks, d) and states are (b, chunks, n, d). Every per-step broadcast then
runs along contiguous memory, and the two contractions over the state axis (C_t . h_t
forward, B_t . lam_t backward) and the two over channels (dB, dC) are small matmuls. This
layout measured faster per step than states with n innermost, most of all at small n.
``selective_scan_batched`` takes token-major tensors directly (EBC's layout);
``selective_scan`` transposes its (b, d, l) inputs once.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Elements of recomputed states held at once in backward (b * chunks-in-group * chunk * n * d);
# 8x that on CUDA.
_BACKWARD_STATE_BUDGET = 24_000_000
# Target elements of one per-step state slice (b * chunks * n * channels); see _channel_block.
_SLICE_ELEMENTS = 400_000


def chunked_scan(uf, df, Af, Bf, Cf, Df, biasf, softplus: bool, chunk: int) -> torch.Tensor:
    """Token-major float32 (b, l, d) / (b, l, n) in, (b, l, d) out."""
    length = uf.shape[1]
    T = max(1, min(chunk, length))
    pad = (-length) % T
    if pad:
        # u = B = C = 0 there, and the scan gives the padded steps delta' = 0 (_step_sizes).
        uf, df, Bf, Cf = (F.pad(t, (0, 0, 0, pad)) for t in (uf, df, Bf, Cf))
    # CPU caches want channel blocks; on a GPU every block would only add kernel launches.
    blk = (uf.shape[2] if uf.is_cuda else
           _channel_block(uf.shape[0], uf.shape[1] // T, Af.shape[-1], uf.shape[2]))
    cut = lambda p, c: None if p is None else p[..., c:c + blk]  # noqa: E731
    ys = [_ChunkedScan.apply(uf[..., c:c + blk], df[..., c:c + blk],
                             Af[..., c:c + blk, :].contiguous(), Bf, Cf, cut(Df, c),
                             cut(biasf, c), softplus, T, pad)
          for c in range(0, uf.shape[2], blk)]
    return (ys[0] if len(ys) == 1 else torch.cat(ys, dim=-1))[:, :length]


def _channel_block(b: int, nc: int, n: int, d: int) -> int:
    """Channels per scan call. Channels scan independently, and per-step slices of about
    _SLICE_ELEMENTS elements stay in cache: at the paper's EBC size (3 x 2048 channels,
    n = 16) blocks of 64-128 channels measured faster than one call over all of them."""
    blk = max(16, _SLICE_ELEMENTS // max(1, b * nc * n) // 16 * 16)
    return d if blk * 2 > d else blk


def _step_view(x: torch.Tensor, nc: int, T: int) -> torch.Tensor:
    """(b, l, k) -> (T, b, nc, k) step-major view, no copy."""
    return x.unflatten(1, (nc, T)).permute(2, 0, 1, 3)


def _steps(x: torch.Tensor, nc: int, T: int) -> torch.Tensor:
    """(b, l, k), any strides -> (T, b, nc, k): step-major, one copy, k innermost. (Strided
    step views without the copy measured no faster at the tiny EBC and slower at the
    paper's.)"""
    return _step_view(x, nc, T).contiguous()


def _unsteps(x: torch.Tensor) -> torch.Tensor:
    """(T, b, nc, k) -> (b, nc * T, k)."""
    T, b, nc, k = x.shape
    return x.permute(1, 2, 0, 3).reshape(b, nc * T, k)


def _per_channel(p: torch.Tensor) -> torch.Tensor:
    """A per-channel parameter (d,) or per-batch-element (b, d) -> (1|b, 1, d)."""
    return p[None, None] if p.dim() == 1 else p[:, None]


def _to_shape(g: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """A (b, d) gradient reduced to parameter p's shape, (d,) or (b, d)."""
    return g.sum(0) if p.dim() == 1 else g


def _channels_first(x: torch.Tensor) -> bool:
    """(b, l, d) x is a transposed view of a (b, d, l) tensor (the mamba-layout API)."""
    return x.stride(1) == 1 and x.shape[2] > 1


def _empty_as(u: torch.Tensor) -> torch.Tensor:
    """A float32 (b, l, d) buffer, token-major, or (b, d, l) underneath when u is."""
    b, length, d = u.shape
    if _channels_first(u):
        return torch.empty(b, d, length, device=u.device).transpose(1, 2)
    return torch.empty(b, length, d, device=u.device)


def _unsteps_plus(yT: torch.Tensor, u: torch.Tensor, D, out: torch.Tensor) -> None:
    """out (b, l, d) <- yT (T, b, nc, d) back in token order, plus D u.

    One pass when out is token-major. When out is a transposed view of a (b, d, l) tensor
    (the mamba-layout API), writing it in place strides badly; a token-major pass and then
    one 2-D transpose per batch element measured faster.
    """
    T, b, nc, d = yT.shape
    target = out
    if _channels_first(out):
        out = torch.empty(out.shape, device=out.device)
    y4, o4 = yT.permute(1, 2, 0, 3), out.view(b, nc, T, d)
    if D is None:
        o4.copy_(y4)
    else:
        torch.addcmul(y4, u.unflatten(1, (nc, T)), _per_channel(D)[:, None], out=o4)
    if target is not out:
        for i in range(b):
            target[i].t().copy_(out[i].t())


def _decay_rates(A: torch.Tensor) -> torch.Tensor:
    """A (d, n) shared by the batch, or (b, d, n) per batch element -> (1|b, 1, n, d)."""
    return (A.t()[None] if A.dim() == 2 else A.transpose(1, 2)).unsqueeze(1).contiguous()


class _Stepper:
    """One scan step h <- exp(delta_t A) h + delta_t u_t B_t on states (b, chunks, n, d)."""

    def __init__(self, An: torch.Tensor, shape: tuple[int, ...], device) -> None:
        self.An = An
        self.a = torch.empty(shape, device=device)

    def decay(self, dt: torch.Tensor) -> torch.Tensor:
        """exp(delta_t A) for dt (b, chunks, d), into a reused buffer."""
        return torch.mul(dt[:, :, None], self.An, out=self.a).exp_()

    def step(self, h: torch.Tensor, dt, dut, Bt) -> torch.Tensor:
        """In place. dt, dut (b, chunks, d); Bt (b, chunks, n)."""
        return h.mul_(self.decay(dt)).addcmul_(dut[:, :, None], Bt[..., None])


class _ChunkedScan(torch.autograd.Function):
    """out (b, l, d) = scan(u, delta') + D u with delta' = softplus(delta + delta_bias) (each
    part optional), on token-major float32 u, delta (b, l, d), B, C (b, l, n) padded to a
    multiple of T steps; D and delta_bias are (d,) or (b, d).

    States are (b, chunks, n, d): d innermost, so every per-step broadcast runs along
    contiguous memory and the C.h and B.lam contractions are matmuls. The delta prologue and
    the D epilogue are fused into the layout changes the scan needs anyway (bias added while
    copying delta step-major, D u added while copying the output back), which saves three
    full passes over (b, l, d) each way.
    """

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, delta_bias, softplus: bool, T: int, pad: int):
        b, length, d = u.shape
        n = A.shape[-1]
        nc = length // T
        pre = torch.empty(T, b, nc, d, device=u.device)  # delta + bias, step-major
        if delta_bias is None:
            pre.copy_(_step_view(delta, nc, T))
        else:
            torch.add(_step_view(delta, nc, T), _per_channel(delta_bias)[None], out=pre)
        dT = _step_sizes(pre, softplus, pad)  # (T, b, nc, d)
        duT = torch.mul(dT, _step_view(u, nc, T), out=torch.empty_like(dT))
        BT, CT = _steps(B, nc, T), _steps(C, nc, T)  # (T, b, nc, n)
        An = _decay_rates(A)
        st = _Stepper(An, (b, nc, n, d), u.device)
        # Pass 1: every chunk from a zero state, all chunks at once. (Keeping the decays for
        # pass 3 was measured slower: a (T, b, chunks, n, d) store streams through memory,
        # recomputing exp(delta_t A) stays in cache.)
        h = u.new_zeros(b, nc, n, d)
        for t in range(T):
            st.step(h, dT[t], duT[t], BT[t])
        decay = torch.exp(dT.sum(0)[:, :, None] * An)  # (b, nc, n, d), a whole chunk's decay
        # Pass 2: carry the true start state of each chunk.
        starts = _carry(h, decay, reverse=False)
        # Pass 3: outputs from the true start states.
        h = starts.clone()
        y = torch.empty(T, b, nc, 1, d, device=u.device)
        for t in range(T):
            st.step(h, dT[t], duT[t], BT[t])
            torch.matmul(CT[t][:, :, None], h, out=y[t])  # C_t . h_t
        ctx.save_for_backward(u, pre, A, BT, CT, starts, decay, D, delta_bias)
        ctx.T, ctx.softplus, ctx.pad = T, softplus, pad
        out = _empty_as(u)
        _unsteps_plus(y[:, :, :, 0], u, D, out)
        return out

    @staticmethod
    def backward(ctx, gy):
        u, pre, A, BT, CT, starts, decay, D, delta_bias = ctx.saved_tensors
        T = ctx.T
        b, length, d = u.shape
        n = A.shape[-1]
        nc = length // T
        gy = gy.float()
        dT = _step_sizes(pre, ctx.softplus, ctx.pad)
        uT = _steps(u, nc, T)
        duT = dT * uT
        gT = _steps(gy, nc, T)
        An = _decay_rates(A)
        st = _Stepper(An, (b, nc, n, d), u.device)

        # Adjoint lam_t = C_t g_t + a_{t+1} lam_{t+1}. A local reverse pass from a zero carry
        # gives mu_c = a_t0 lam_t0 per chunk; carries K_c (a of the first step of chunk c+1
        # times lam there) then run right to left: K_{c-1} = mu_c + decay_c K_c.
        lam = u.new_zeros(b, nc, n, d)
        for t in range(T - 1, -1, -1):
            lam.addcmul_(gT[t][:, :, None], CT[t][..., None]).mul_(st.decay(dT[t]))
        carries = _carry(lam, decay, reverse=True)

        du = torch.empty(T, b, nc, 1, d, device=u.device)
        ddelta = torch.empty_like(du)
        dB = torch.empty(T, b, nc, 1, n, device=u.device)
        dC = torch.empty_like(dB)
        qsum = u.new_zeros(b, n, d)  # sum over t of q_t delta_t, for dA
        ones = u.new_ones(1, 1, 1, n)
        budget = _BACKWARD_STATE_BUDGET * (8 if u.is_cuda else 1)
        group = max(1, min(nc, budget // max(1, b * d * T * n)))
        # One store for the recomputed states, reused by every group (fresh large buffers
        # cost a page fault per 4 KiB on first write, which dominated when allocated per
        # group). Decays are recomputed where needed, which stays in cache.
        store = torch.empty(T * b * group * n * d, device=u.device)
        q = torch.empty(b, group, n, d, device=u.device)
        bu, qd = torch.empty_like(q), torch.empty_like(q)
        lb = torch.empty(b, group, 1, d, device=u.device)
        for c0 in range(0, nc, group):
            sl = slice(c0, min(c0 + group, nc))
            g = sl.stop - sl.start
            if g < group:
                q, bu, qd, lb = q[:, :g], bu[:, :g], qd[:, :g], lb[:, :g]
            hs = store[:T * b * g * n * d].view(T, b, g, n, d)
            a = bu  # decays share the scratch buffer bu: each is used before bu is rewritten
            for t in range(T):  # recompute this group's states h_t
                torch.mul(dT[t][:, sl, None], An, out=a).exp_()
                torch.mul(hs[t - 1] if t else starts[:, sl], a, out=hs[t])
                hs[t].addcmul_(duT[t][:, sl, None], BT[t][:, sl, :, None])
            lam = carries[:, sl].clone()
            qd.zero_()
            for t in range(T - 1, -1, -1):
                Bt, Ct = BT[t][:, sl], CT[t][:, sl]  # (b, g, n)
                gt, dt, dut = gT[t][:, sl, None], dT[t][:, sl, None], duT[t][:, sl, None]
                lam.addcmul_(gt, Ct[..., None])  # lam_t
                ht = hs[t]
                torch.matmul(gt, ht.transpose(2, 3), out=dC[t][:, sl])  # sum over d of g_t h_t
                torch.matmul(Bt[:, :, None], lam, out=lb)  # sum over n of lam_t B_t
                torch.mul(lb, dt, out=du[t][:, sl])
                torch.matmul(dut, lam.transpose(2, 3), out=dB[t][:, sl])  # sum over d
                # a_t h_{t-1} = h_t - b_t, so the decay's gradient needs no h_{t-1}.
                torch.mul(dut, Bt[..., None], out=bu)
                torch.sub(ht, bu, out=q).mul_(lam)  # dL/d(delta_t A)
                dd = torch.matmul(ones, torch.mul(q, An, out=bu))  # sum over n of q A
                torch.addcmul(dd, lb, uT[t][:, sl, None], out=ddelta[t][:, sl])
                qd.addcmul_(q, dt)
                lam.mul_(torch.mul(dt, An, out=bu).exp_())  # a_t lam_t, for step t - 1
            qsum += qd.sum(1)
        qsum = qsum.transpose(1, 2)  # (b, d, n)
        dA = qsum if A.dim() == 3 else qsum.sum(0)
        gu = _empty_as(u)
        _unsteps_plus(du[:, :, :, 0], gy, D, gu)  # the scan's gradient plus D g
        gpre = ddelta[:, :, :, 0]
        if ctx.softplus:
            gpre = gpre.mul_(torch.sigmoid(pre))
        gD = gbias = None
        if D is not None and ctx.needs_input_grad[5]:
            gD = _to_shape((gy * u).sum(1), D)
        if delta_bias is not None and ctx.needs_input_grad[6]:
            gbias = _to_shape(gpre.sum((0, 2)), delta_bias)
        return (gu, _unsteps(gpre), dA, _unsteps(dB[:, :, :, 0]), _unsteps(dC[:, :, :, 0]),
                gD, gbias, None, None, None)


def _step_sizes(pre: torch.Tensor, softplus: bool, pad: int) -> torch.Tensor:
    """delta' (T, b, nc, d) from delta + bias; the last ``pad`` steps (padding to whole
    chunks) get step 0, so they leave the state as it is whatever the bias and A are."""
    dT = F.softplus(pre) if softplus else pre.clone() if pad else pre
    if pad:
        dT[-pad:, :, -1] = 0
    return dT


def _carry(local: torch.Tensor, decay: torch.Tensor, reverse: bool) -> torch.Tensor:
    """Chain per-chunk results along the chunk axis (dim 1) through the chunk decays.

    Forward: start states S_0 = 0, S_c = decay_{c-1} S_{c-1} + local_{c-1}.
    Reverse (adjoint carries): K_last = 0, K_c = decay_{c+1} K_{c+1} + local_{c+1}.
    """
    out = torch.zeros_like(local)
    nc = local.shape[1]
    steps = range(nc - 2, -1, -1) if reverse else range(1, nc)
    k = 1 if reverse else -1
    for c in steps:
        torch.addcmul(local[:, c + k], decay[:, c + k], out[:, c + k], out=out[:, c])
    return out
