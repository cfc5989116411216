"""The fused and the chunked selective scan against the loop reference: outputs and every
gradient. Tests that take ``impl`` run once per implementation; the chunked algorithm's own
mechanics (groups of chunks, channel blocks, padding) run on it alone."""

import importlib

import pytest
import torch

from oebevseg_core.ops import selective_scan, selective_scan_ref
from tests.conftest import require_cpu_kernels

ss = importlib.import_module("oebevseg_core.ops.selective_scan")  # the module, not the function
cs = importlib.import_module("oebevseg_core.ops.chunked_scan")


def pytest_generate_tests(metafunc):
    if "impl" in metafunc.fixturenames:
        metafunc.parametrize("impl", ["fused", "chunked"], indirect=True)


def force_chunked(monkeypatch):
    monkeypatch.setattr(ss.cpu_kernels, "available", lambda t: False)


@pytest.fixture
def impl(request, monkeypatch):
    """Which implementation selective_scan runs on CPU."""
    if request.param == "chunked":
        force_chunked(monkeypatch)
    else:
        require_cpu_kernels()
    return request.param


@pytest.fixture
def chunked(monkeypatch):
    force_chunked(monkeypatch)


def _inputs(b=2, d=6, length=230, n=4, seed=0, big_steps=False):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    delta = r(b, d, length) * 0.5 + (1.5 if big_steps else -1.0)
    A = -(torch.rand(d, n, generator=g) * 15 + 1)  # A in [-16, -1] as Mamba's init
    return dict(u=r(b, d, length), delta=delta, A=A, B=r(b, n, length), C=r(b, n, length),
                D=r(d), z=r(b, d, length), delta_bias=r(d) * 0.1)


def _run(fn, inputs, softplus=True, **kw):
    leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    out = fn(**leaves, delta_softplus=softplus, **kw)
    g = torch.linspace(-1, 1, out.numel()).reshape(out.shape)
    (out * g).sum().backward()
    return out.detach(), {k: v.grad for k, v in leaves.items()}


@pytest.mark.parametrize("length,chunk", [(230, 50), (100, 100), (7, 100), (64, 1), (301, 64)])
def test_matches_loop_reference_outputs_and_gradients(length, chunk, impl):
    inputs = _inputs(length=length)
    ref, gref = _run(selective_scan_ref, inputs)
    out, gout = _run(selective_scan, inputs, chunk=chunk)
    # float32 sums in another order: differences of a few 1e-4 on values up to ~50.
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)
    for k in inputs:
        torch.testing.assert_close(gout[k], gref[k], rtol=1e-3, atol=1e-3, msg=k)


def test_without_softplus_matches_loop_reference(impl):
    """delta used as given (plus the bias): positive steps, no softplus."""
    inputs = _inputs(length=230)
    inputs["delta"] = inputs["delta"].abs() * 0.1
    ref, gref = _run(selective_scan_ref, inputs, softplus=False)
    out, gout = _run(selective_scan, inputs, softplus=False, chunk=50)
    # float32 sums in another order: differences of a few 1e-4 on values up to ~50.
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)
    for k in inputs:
        torch.testing.assert_close(gout[k], gref[k], rtol=1e-3, atol=1e-3, msg=k)


def test_backward_in_groups_of_chunks_matches(chunked, monkeypatch):
    """Backward recomputes states a few chunks at a time when they would not fit."""
    inputs = _inputs(length=400)
    ref, gref = _run(selective_scan, inputs, chunk=40)
    monkeypatch.setattr(cs, "_BACKWARD_STATE_BUDGET", 2 * 6 * 40 * 4 * 3)  # b d T n x 3 chunks
    out, gout = _run(selective_scan, inputs, chunk=40)
    torch.testing.assert_close(out, ref)
    for k in inputs:
        torch.testing.assert_close(gout[k], gref[k], rtol=1e-5, atol=1e-5, msg=k)


def test_optional_arguments_are_optional(impl):
    inputs = _inputs(length=90)
    for drop in ("D", "z", "delta_bias"):
        kw = {k: v for k, v in inputs.items() if k != drop}
        torch.testing.assert_close(selective_scan(**kw, chunk=32, delta_softplus=True),
                                   selective_scan_ref(**kw, delta_softplus=True),
                                   rtol=1e-3, atol=1e-3)


def test_large_steps_over_long_sequences_stay_finite(impl):
    """delta * A summed over a chunk reaches -1e3: cumulative-log formulations overflow."""
    inputs = _inputs(b=1, d=4, length=3000, big_steps=True)
    out, grads = _run(selective_scan, inputs)
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(g).all() for g in grads.values())
    ref = selective_scan_ref(**inputs, delta_softplus=True)
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)


def test_float32_state_under_autocast(impl):
    inputs = {k: v.to(torch.bfloat16) for k, v in _inputs(length=500).items()}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = selective_scan(**inputs, delta_softplus=True)
    assert out.dtype == torch.bfloat16
    ref = selective_scan_ref(**{k: v.float() for k, v in inputs.items()}, delta_softplus=True)
    torch.testing.assert_close(out.float(), ref, rtol=2e-2, atol=2e-2)


def test_bad_shapes_raise_value_error():
    inputs = _inputs(length=10)
    with pytest.raises(ValueError, match="u must have 3 dims"):
        selective_scan(**{**inputs, "u": inputs["u"][0]})
    with pytest.raises(ValueError, match="complex"):
        selective_scan(**{**inputs, "A": inputs["A"].to(torch.complex64)})


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_path_matches_reference():
    inputs = {k: v.cuda() for k, v in _inputs(length=300).items()}
    out = selective_scan(**inputs, delta_softplus=True)
    ref = selective_scan_ref(**inputs, delta_softplus=True)
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)


def test_channel_blocks_match_one_call(chunked, monkeypatch):
    """Wide inputs scan in blocks of channels (cache-sized slices); blocks change nothing."""
    inputs = _inputs(b=1, d=40, length=120)
    ref, gref = _run(selective_scan, inputs, chunk=30)
    monkeypatch.setattr(cs, "_SLICE_ELEMENTS", 16 * 4 * 4)  # blocks of 16, 16 and 8 channels
    assert cs._channel_block(1, 4, 4, 40) == 16
    out, gout = _run(selective_scan, inputs, chunk=30)
    torch.testing.assert_close(out, ref)
    for k in inputs:
        torch.testing.assert_close(gout[k], gref[k], msg=k)


def test_padding_steps_leave_no_trace_even_with_growing_states(impl):
    """The tail that pads the sequence to whole chunks must not step the state: with A > 0 and
    softplus(bias) > 0 a stepping tail would overflow and poison the gradients with NaN."""
    inputs = _inputs(b=1, d=4, length=230)
    inputs["delta"] = torch.full_like(inputs["delta"], -10.0)  # real steps ~ 4.5e-5
    inputs["A"] = torch.full_like(inputs["A"], 10.0)  # growing modes (allowed by the API)
    inputs["delta_bias"] = torch.zeros_like(inputs["delta_bias"])
    ref, gref = _run(selective_scan_ref, inputs)
    out, gout = _run(selective_scan, inputs, chunk=100)  # 70 padded steps
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)
    for k in inputs:
        assert torch.isfinite(gout[k]).all(), k
        torch.testing.assert_close(gout[k], gref[k], rtol=1e-3, atol=1e-3, msg=k)


def test_batched_scan_per_element_and_through_the_kernel_path(monkeypatch, impl):
    """selective_scan_batched equals one selective_scan per element (own A, D, bias), and its
    mamba_ssm path (one kernel call per element, (b, d, l) layout) is wired the same way:
    here the loop reference stands in for the CUDA kernel."""
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    e, d, length, n = 3, 5, 130, 4
    u, delta, B, C = r(e, length, d), r(e, length, d) - 1, r(e, length, n), r(e, length, n)
    A, D, bias = -(torch.rand(e, d, n, generator=g) * 8 + 1), r(e, d), r(e, d) * 0.1
    ours = ss.selective_scan_batched(u, delta, A, B, C, D, bias, chunk=50)
    per_element = torch.cat([
        selective_scan(u[i:i + 1].transpose(1, 2), delta[i:i + 1].transpose(1, 2), A[i],
                       B[i:i + 1].transpose(1, 2), C[i:i + 1].transpose(1, 2), D=D[i],
                       delta_bias=bias[i], delta_softplus=True).transpose(1, 2)
        for i in range(e)])
    torch.testing.assert_close(ours, per_element)
    monkeypatch.setattr(ss, "_use_kernel", lambda t: True)
    monkeypatch.setattr(ss, "_mamba_scan_fn", lambda *a: selective_scan_ref(
        *a[:5], D=a[5], z=a[6], delta_bias=a[7], delta_softplus=a[8]))
    torch.testing.assert_close(ss.selective_scan_batched(u, delta, A, B, C, D, bias), ours,
                               rtol=1e-4, atol=1e-4)


def test_output_is_contiguous_b_d_l_like_mamba_ssm(impl):
    for length, chunk in ((300, 100), (230, 100)):  # whole chunks, and a padded tail
        out = selective_scan(**_inputs(length=length), delta_softplus=True, chunk=chunk)
        assert out.shape == (2, 6, length) and out.is_contiguous()


def _loop64(u, delta, A, B, C, D, delta_bias):
    """An independent float64 loop (softplus on): y_t = C_t h_t + D u_t,
    h_t = exp(dt_t A) h_{t-1} + dt_t u_t B_t."""
    dt = torch.nn.functional.softplus(delta + delta_bias[:, None])
    h = torch.zeros(*u.shape[:2], A.shape[1], dtype=torch.float64)
    ys = []
    for t in range(u.shape[-1]):
        h = torch.exp(dt[..., t, None] * A) * h + (dt[..., t] * u[..., t])[..., None] * \
            B[:, None, :, t]
        ys.append((h * C[:, None, :, t]).sum(-1) + D * u[..., t])
    return torch.stack(ys, -1)


def _grads_against_loop64(inputs):
    """(ours, float64's) gradients of the same loss, ours from float32 inputs."""
    keys = ("u", "delta", "A", "B", "C", "D", "delta_bias")
    x32 = {k: inputs[k].float().clone().requires_grad_() for k in keys}
    x64 = {k: inputs[k].double().clone().requires_grad_() for k in keys}
    out = selective_scan(**x32, delta_softplus=True)
    g = torch.linspace(-1, 1, out.numel()).reshape(out.shape)
    (out * g).sum().backward()
    (_loop64(**x64) * g.double()).sum().backward()
    return {k: x32[k].grad.double() for k in keys}, {k: x64[k].grad for k in keys}


def test_the_step_size_gradient_holds_for_very_negative_pre_activations(impl):
    """softplus'(pre) = sigmoid(pre): at pre in [-16, -10] it must not come from
    1 - exp(-softplus(pre)), which cancels to a few bits (and to 0 below about -17)."""
    g = torch.Generator().manual_seed(3)
    b, d, length, n = 1, 8, 60, 4
    inputs = dict(u=torch.randn(b, d, length, generator=g),
                  delta=-16 + 6 * torch.rand(b, d, length, generator=g),
                  A=-(torch.rand(d, n, generator=g) + 0.5),
                  B=torch.randn(b, n, length, generator=g),
                  C=torch.randn(b, n, length, generator=g), D=torch.randn(d, generator=g),
                  delta_bias=torch.zeros(d))
    ours, want = _grads_against_loop64(inputs)
    rel = (ours["delta"] - want["delta"]).abs() / want["delta"].abs().clamp_min(1e-30)
    assert rel.median() < 1e-4 and rel.max() < 1e-2, (rel.median(), rel.max())


def test_the_decay_gradient_stays_exact_where_the_decay_underflows(impl):
    """exp(dt A) underflows to 0 (dt about 3, A = -100): the true dA is about 1e-130; a_t h_{t-1}
    taken as h_t - dt u B would be rounding noise of the size of h_t."""
    g = torch.Generator().manual_seed(4)
    b, d, length, n = 1, 8, 40, 4
    inputs = dict(u=torch.randn(b, d, length, generator=g),
                  delta=3 + 0.1 * torch.randn(b, d, length, generator=g),
                  A=torch.full((d, n), -100.0), B=torch.randn(b, n, length, generator=g),
                  C=torch.randn(b, n, length, generator=g), D=torch.randn(d, generator=g),
                  delta_bias=torch.zeros(d))
    ours, want = _grads_against_loop64(inputs)
    assert want["A"].abs().max() < 1e-100
    assert ours["A"].abs().max() < 1e-30, ours["A"].abs().max()
    for k in ("u", "delta", "B", "C"):  # the rest still agrees with float64
        torch.testing.assert_close(ours[k], want[k], rtol=1e-4, atol=1e-5)
