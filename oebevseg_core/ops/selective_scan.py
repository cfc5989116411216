"""Mamba's selective scan, with mamba_ssm ``selective_scan_fn`` semantics.

    h_t = exp(delta_t * A) h_{t-1} + delta_t * B_t * u_t        (per channel d, state n)
    y_t = C_t . h_t + D * u_t,   out = y * silu(z)

Shapes: u, delta, z (b, d, l); A (d, n) real; B, C (b, n, l); D, delta_bias (d,).

Three implementations behind one function:

* ``selective_scan_ref``: a plain loop with autograd (the reference the others are held to).
* the default, ``_ChunkedScan``: a two-level blocked scan. The sequence is cut into chunks of
  ``chunk`` steps; a loop over the steps of a chunk runs all chunks at once from a zero state,
  a short loop over chunks carries the true start state of each chunk, and a second pass over
  the steps produces the outputs. The custom backward recomputes the states chunk group by
  chunk group instead of keeping the (b, d, l, n) state from the forward pass. Decays are only
  ever multiplied (never exp of a difference of cumulative sums, which overflows at real step
  sizes), and the state is float32 even under autocast.
* mamba_ssm's CUDA kernel, when it is importable and the tensors are on CUDA.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

try:  # optional fast path
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _mamba_scan_fn
except Exception:  # noqa: BLE001 - any import failure means "not available"
    _mamba_scan_fn = None

DEFAULT_CHUNK = 100
# Elements of recomputed per-step tensors held at once in backward (states and decays, each
# b * d * chunks-in-group * chunk * n); 8x that on CUDA.
_BACKWARD_STATE_BUDGET = 48_000_000


def _prepare_delta(delta, delta_bias, delta_softplus):
    if delta_bias is not None:
        delta = delta + delta_bias[..., None]
    if delta_softplus:
        delta = F.softplus(delta)
    return delta


def _finish(y, u, D, z):
    if D is not None:
        y = y + u * D[..., None]
    if z is not None:
        y = y * F.silu(z)
    return y


def selective_scan_ref(u, delta, A, B, C, D=None, z=None, delta_bias=None,
                       delta_softplus=False):
    """Loop reference: one step at a time, autograd through every step."""
    dtype_in = u.dtype
    u, delta, A, B, C = (t.float() for t in (u, delta, A, B, C))
    delta = _prepare_delta(delta, delta_bias.float() if delta_bias is not None else None,
                           delta_softplus)
    b, d, _ = u.shape
    x = u.new_zeros(b, d, A.shape[1])
    dA = torch.exp(delta.transpose(1, 2)[..., None] * A).unbind(1)  # l x (b, d, n)
    du = (delta * u).unbind(2)  # l x (b, d)
    Bs, Cs = B.unbind(2), C.unbind(2)  # l x (b, n)
    ys = []
    for a_t, du_t, b_t, c_t in zip(dA, du, Bs, Cs):
        x = a_t * x + du_t[..., None] * b_t[:, None]
        ys.append((x * c_t[:, None]).sum(-1))
    y = torch.stack(ys, dim=2)
    out = _finish(y, u, D.float() if D is not None else None, z.float() if z is not None else z)
    return out.to(dtype_in)


def _steps(x: torch.Tensor, nc: int, T: int) -> torch.Tensor:
    """(b, k, l) -> (T, b, k, nc): step-major so each step's slice is contiguous."""
    b, k, _ = x.shape
    return x.unflatten(-1, (nc, T)).permute(3, 0, 1, 2).contiguous()  # one copy, any strides


def _steps_state(x: torch.Tensor, nc: int, T: int) -> torch.Tensor:
    """(b, n, l) -> (T, b, 1, nc, n): B or C laid out to broadcast against (b, d, nc, n)."""
    b, n, _ = x.shape
    return x.unflatten(-1, (nc, T)).permute(3, 0, 2, 1).unsqueeze(2).contiguous()


def _unsteps(x: torch.Tensor) -> torch.Tensor:
    """(T, b, k, nc) -> (b, k, nc * T)."""
    T, b, k, nc = x.shape
    return x.permute(1, 2, 3, 0).reshape(b, k, nc * T)


def _unsteps_state(x: torch.Tensor) -> torch.Tensor:
    """(T, b, 1, nc, n) -> (b, n, nc * T)."""
    T, b, _, nc, n = x.shape
    return x[:, :, 0].permute(1, 3, 2, 0).reshape(b, n, nc * T)


class _Stepper:
    """One scan step h <- exp(delta_t A) h + delta_t u_t B_t, with reused buffers."""

    def __init__(self, An: torch.Tensor, shape: tuple[int, ...], device) -> None:
        self.An = An
        self.a = torch.empty(shape, device=device)
        self.bu = torch.empty(shape, device=device)

    def decay(self, dt: torch.Tensor) -> torch.Tensor:
        torch.mul(dt[..., None], self.An, out=self.a)
        return torch.exp(self.a, out=self.a)

    def step(self, h: torch.Tensor, dt, dut, Bt) -> torch.Tensor:
        """In place: h <- exp(delta_t A) h + delta_t u_t B_t."""
        torch.mul(dut[..., None], Bt, out=self.bu)
        return h.mul_(self.decay(dt)).add_(self.bu)


class _ChunkedScan(torch.autograd.Function):
    """y = scan(u, delta, A, B, C) on float32 inputs already padded to nc * T steps."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C, T: int):
        b, d, length = u.shape
        n = A.shape[-1]
        nc = length // T
        dT, duT = _steps(delta, nc, T), _steps(delta * u, nc, T)  # (T, b, d, nc)
        BT, CT = _steps_state(B, nc, T), _steps_state(C, nc, T)  # (T, b, 1, nc, n)
        An = _decay_rates(A)  # (1 or b, d, 1, n)
        st = _Stepper(An, (b, d, nc, n), u.device)
        # Pass 1: every chunk from a zero state, all chunks at once. (Keeping the decays for
        # pass 3 was measured slower: a (T, b, d, chunks, n) store streams through memory,
        # recomputing exp(delta_t A) stays in cache.)
        h = u.new_zeros(b, d, nc, n)
        for t in range(T):
            st.step(h, dT[t], duT[t], BT[t])
        decay = torch.exp(delta.unflatten(-1, (nc, T)).sum(-1)[..., None] * An)  # (b, d, nc, n)
        # Pass 2: carry the true start state of each chunk.
        starts = _carry_forward(h, decay)
        # Pass 3: outputs from the true start states.
        h = starts.clone()
        y = torch.empty(T, b, d, nc, device=u.device)
        for t in range(T):
            st.step(h, dT[t], duT[t], BT[t])
            torch.sum(torch.mul(h, CT[t], out=st.bu), dim=-1, out=y[t])
        ctx.save_for_backward(u, delta, A, B, C, starts, decay)
        ctx.T = T
        return _unsteps(y)

    @staticmethod
    def backward(ctx, gy):
        u, delta, A, B, C, starts, decay = ctx.saved_tensors
        T = ctx.T
        b, d, length = u.shape
        n = A.shape[-1]
        nc = length // T
        uT, dT, duT = _steps(u, nc, T), _steps(delta, nc, T), _steps(delta * u, nc, T)
        BT, CT = _steps_state(B, nc, T), _steps_state(C, nc, T)
        gT = _steps(gy.float(), nc, T)
        An = _decay_rates(A)
        st = _Stepper(An, (b, d, nc, n), u.device)

        # Adjoint lam_t = C_t g_t + a_{t+1} lam_{t+1}. A local reverse pass from a zero carry
        # gives mu_c = a_t0 lam_t0 per chunk; carries K_c (a of the first step of chunk c+1
        # times lam there) then run right to left: K_{c-1} = mu_c + decay_c K_c.
        lam = u.new_zeros(b, d, nc, n)
        for t in range(T - 1, -1, -1):
            torch.mul(gT[t][..., None], CT[t], out=st.bu)
            lam.add_(st.bu).mul_(st.decay(dT[t]))
        carries = torch.zeros_like(lam)
        for c in range(nc - 2, -1, -1):
            carries[:, :, c] = lam[:, :, c + 1] + decay[:, :, c + 1] * carries[:, :, c + 1]

        du = torch.empty(T, b, d, nc, device=u.device)
        ddelta = torch.empty_like(du)
        dB = torch.empty(T, b, 1, nc, n, device=u.device)
        dC = torch.empty_like(dB)
        dA = torch.zeros_like(A)
        budget = _BACKWARD_STATE_BUDGET * (8 if u.is_cuda else 1)
        group = max(1, min(nc, budget // max(1, 2 * b * d * T * n)))
        for c0 in range(0, nc, group):
            sl = slice(c0, min(c0 + group, nc))
            g = sl.stop - sl.start
            # Recompute this group's decays a_t and states h_t, in place in the stores.
            hs = torch.empty(T, b, d, g, n, device=u.device)
            decays = torch.empty_like(hs)
            for t in range(T):
                a = torch.mul(dT[t][:, :, sl, None], An, out=decays[t]).exp_()
                torch.mul(hs[t - 1] if t else starts[:, :, sl], a, out=hs[t])
                hs[t].addcmul_(duT[t][:, :, sl, None], BT[t][:, :, sl])
            lam = carries[:, :, sl].clone()
            q = torch.empty(b, d, g, n, device=u.device)
            bu = torch.empty_like(q)
            qd = torch.zeros_like(q)  # sum over t of q_t delta_t, for dA
            for t in range(T - 1, -1, -1):
                Bt, Ct = BT[t][:, :, sl], CT[t][:, :, sl]  # (b, 1, g, n)
                gt, dt, dut = gT[t][:, :, sl], dT[t][:, :, sl], duT[t][:, :, sl]
                lam.addcmul_(gt[..., None], Ct)  # lam_t
                ht = hs[t]
                torch.sum(torch.mul(ht, gt[..., None], out=bu), dim=1, out=dC[t][:, 0, sl])
                lb = torch.mul(lam, Bt, out=bu).sum(-1)
                torch.mul(lb, dt, out=du[t][:, :, sl])
                # a_t h_{t-1} = h_t - b_t, so the decay's gradient needs no h_{t-1}.
                torch.mul(dut[..., None], Bt, out=bu)
                torch.sub(ht, bu, out=q).mul_(lam)  # dL/d(delta_t A)
                dd = torch.mul(q, An, out=bu).sum(-1)
                torch.addcmul(dd, lb, uT[t][:, :, sl], out=ddelta[t][:, :, sl])
                qd.addcmul_(q, dt[..., None])
                torch.sum(torch.mul(lam, dut[..., None], out=bu), dim=1, out=dB[t][:, 0, sl])
                lam.mul_(decays[t])  # a_t lam_t, for step t - 1
            qsum = qd.sum(2)  # (b, d, n)
            dA += qsum if A.dim() == 3 else qsum.sum(0)
            del hs, decays

        return _unsteps(du), _unsteps(ddelta), dA, _unsteps_state(dB), _unsteps_state(dC), None


def _decay_rates(A: torch.Tensor) -> torch.Tensor:
    """A (d, n) shared by the batch, or (b, d, n) per batch element -> (1|b, d, 1, n)."""
    return A[None, :, None, :] if A.dim() == 2 else A[:, :, None, :]


def _carry_forward(h_local: torch.Tensor, decay: torch.Tensor) -> torch.Tensor:
    """Start state of every chunk: S_0 = 0, S_c = decay_{c-1} S_{c-1} + h_local_{c-1}."""
    starts = torch.zeros_like(h_local)
    for c in range(1, h_local.shape[2]):
        starts[:, :, c] = decay[:, :, c - 1] * starts[:, :, c - 1] + h_local[:, :, c - 1]
    return starts


def selective_scan_batched(u, delta, A, B, C, D, delta_bias, chunk: int = DEFAULT_CHUNK):
    """Several independent scans in one call, each batch element with its own parameters.

    Like ``selective_scan`` with delta_softplus=True and no z, but A (b, d, n), D (b, d) and
    delta_bias (b, d) are per batch element: EBC runs its three scan branches (each with its
    own A, D and dt bias) as one call, which amortises the per-step cost of the chunked
    algorithm. Pure PyTorch; the reference is one ``selective_scan`` per element.
    """
    dtype_in = u.dtype
    with torch.autocast(device_type=u.device.type, enabled=False):
        uf = u.float()
        df = F.softplus(delta.float() + delta_bias.float()[..., None])
        y = _scan_padded(uf, df, A.float(), B.float(), C.float(), chunk)
        out = y + uf * D.float()[..., None]
    return out.to(dtype_in)


def _scan_padded(uf, df, Af, Bf, Cf, chunk: int) -> torch.Tensor:
    length = uf.shape[-1]
    T = max(1, min(chunk, length))
    pad = (-length) % T
    if pad:
        # delta = 0 leaves the state untouched and u = B = C = 0 adds nothing.
        uf, df, Bf, Cf = (F.pad(t, (0, pad)) for t in (uf, df, Bf, Cf))
    # No .contiguous() here: _steps makes the one step-major copy each tensor needs.
    return _ChunkedScan.apply(uf, df, Af.contiguous(), Bf, Cf, T)[..., :length]


def selective_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                   chunk: int = DEFAULT_CHUNK):
    """Selective scan with mamba_ssm ``selective_scan_fn`` semantics (see module docstring).

    Differentiable in every tensor argument. Returns (b, d, l) in u's dtype.
    """
    for name, t, dims in (("u", u, 3), ("delta", delta, 3), ("A", A, 2), ("B", B, 3),
                          ("C", C, 3)):
        if t.dim() != dims:
            raise ValueError(f"selective_scan: {name} must have {dims} dims, got {tuple(t.shape)}")
    if A.is_complex():
        raise ValueError("selective_scan: complex A is not supported")
    if _mamba_scan_fn is not None and u.is_cuda:
        return _mamba_scan_fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    dtype_in = u.dtype
    with torch.autocast(device_type=u.device.type, enabled=False):
        uf, df = u.float(), delta.float()
        df = _prepare_delta(df, delta_bias.float() if delta_bias is not None else None,
                            delta_softplus)
        y = _scan_padded(uf, df, A.float(), B.float(), C.float(), chunk)
        out = _finish(y, u.float(), D.float() if D is not None else None,
                      z.float() if z is not None else None)
    return out.to(dtype_in)
