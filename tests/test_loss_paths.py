"""The two implementations of the losses: the fused sweeps (hand-written backward)
and the plain autograd formulation, over layouts, dtypes and options; where
"auto" must take the plain one (torch.func, double backward, forward AD, tensor
subclasses, float64); gradcheck of the plain one; NaN-safety of the CB losses."""
import math

import pytest
import torch
import torch.autograd.forward_ad as fwAD
from hypothesis import given, settings
from hypothesis import strategies as st

from stepreg import StepwiseConfig, cb_l1_loss, cb_smooth_l1_loss, sequence_loss, stepwise_loss
from stepreg.targets import downsample_disparity

LAYOUTS = ("contiguous", "transposed", "channels_last", "sliced")


def laid_out(x: torch.Tensor, layout: str):
    """``(leaf, view)``: a leaf holding ``x``'s values and a view of it equal to ``x``
    with the given memory layout (``view`` carries the gradient to ``leaf``)."""
    if layout == "contiguous":
        leaf = x.detach().clone().requires_grad_()
        return leaf, lambda t: t
    if layout == "transposed":  # last two dims swapped in memory
        leaf = x.detach().mT.contiguous().requires_grad_()
        return leaf, lambda t: t.mT
    if layout == "channels_last":
        fmt = torch.channels_last if x.dim() == 4 else torch.channels_last_3d
        leaf = x.detach().contiguous(memory_format=fmt).requires_grad_()
        return leaf, lambda t: t
    # a strided slice of a larger tensor (every other column, one row of margin)
    h, w = x.shape[-2:]
    big = torch.zeros(x.shape[:-2] + (h + 2, 2 * w + 1), dtype=x.dtype)
    big[..., 1:h + 1, 1::2] = x.detach()
    leaf = big.requires_grad_()
    return leaf, lambda t: t[..., 1:h + 1, 1::2]


def make_inputs(seed, n, b, h, w, dtype, holes, far):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(b, 1, h, w, generator=g) * 60 + 1
    valid = torch.rand(b, 1, h, w, generator=g) > (0.3 if holes else -1.0)
    gt[0, 0, 0, 0] = math.nan  # non-finite ground truth: invalid
    spread = 30.0 if far else 3.0
    init = gt.nan_to_num(0) + torch.randn(b, 1, h, w, generator=g) * spread
    preds = torch.stack([init + torch.randn(b, 1, h, w, generator=g) * spread / (k + 2) for k in range(n)])
    hl, wl = max(1, h // 4), max(1, w // 4)
    prevs = torch.rand(n, b, 1, hl, wl, generator=g) * 15
    deltas = torch.randn(n, b, 1, hl, wl, generator=g) * 3
    return gt, valid, init.to(dtype), preds.to(dtype), prevs, deltas.to(dtype)


def run(impl, layout, stacked, gt, valid, init, preds, prevs, deltas, cfg, use_init):
    """Loss and the gradients (in logical layout) w.r.t. init, each prediction and each delta."""
    init_leaf, init_view = laid_out(init, layout if layout != "channels_last" else "contiguous")
    if stacked:
        p_leaf, p_view = laid_out(preds, layout)
        p_in = p_view(p_leaf)
    else:
        pairs = [laid_out(p, layout) for p in preds.unbind(0)]
        p_in = [view(leaf) for leaf, view in pairs]
    d_leaf, d_view = laid_out(deltas, layout)
    out = stepwise_loss(p_in, gt, valid, init=init_view(init_leaf) if use_init else None, prevs=prevs,
                        deltas=d_view(d_leaf), config=cfg, implementation=impl)
    out.total.backward()
    if stacked:
        gp = p_view(p_leaf.grad)
    else:
        gp = torch.stack([view(leaf.grad) for leaf, view in pairs])
    gi = init_view(init_leaf.grad) if use_init else None
    gd = d_view(d_leaf.grad) if d_leaf.grad is not None else None
    return out, gi, gp, gd


def ties(gt, init, preds, cfg, use_init):
    """Pixels where a prediction sits on its target up to rounding (|r| < 1e-3 px):
    there |r| has no derivative and either path may take either subgradient
    (with bf16/fp16 predictions such exact ties are common)."""
    gt = gt.double().nan_to_num(0)
    prev = init.double() if use_init else torch.zeros_like(gt)
    out = []
    for p in preds.double().unbind(0):
        reach = cfg.m * cfg.full_span
        target = prev + torch.clamp(gt - prev, -reach, reach) if cfg.segment else gt
        out.append((p - target).abs() < 1e-3)
        prev = p
    return torch.stack(out)


def close(a, b, dtype, ignore=None):
    if a is None or b is None:
        assert (a is None or not torch.any(a)) and (b is None or not torch.any(b))
        return
    assert a.dtype == b.dtype
    a, b = a.float(), b.float()
    if ignore is not None:
        a, b = torch.where(ignore, 0.0, a), torch.where(ignore, 0.0, b)
    assert torch.isfinite(a).all()
    scale = b.abs().max().clamp_min(1e-12)
    rtol = 1e-5 if dtype == torch.float32 else 1e-2
    torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * scale)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    layout=st.sampled_from(LAYOUTS),
    stacked=st.booleans(),
    dtype=st.sampled_from([torch.float32, torch.float16, torch.bfloat16]),
    n=st.integers(1, 4),
    b=st.integers(1, 2),
    h=st.integers(4, 13),
    w=st.integers(4, 19),
    m=st.sampled_from([0.5, 2.0, 5.0]),
    span=st.sampled_from([1.0, 6.0]),
    dcb=st.sampled_from([None, 0.5, 0.8]),
    max_weight=st.sampled_from([1.0, 1.5, 3.0]),
    preset=st.sampled_from(["paper", "reference", "baseline"]),
    holes=st.booleans(),
    use_init=st.booleans(),
    low_res=st.booleans(),
    far=st.booleans(),
)
def test_fused_equals_autograd_for_any_layout_dtype_and_options(seed, layout, stacked, dtype, n, b, h, w, m, span,
                                                               dcb, max_weight, preset, holes, use_init, low_res, far):
    cfg = getattr(StepwiseConfig, preset)(m=m, max_disp=50.0, full_span=span, max_weight=max_weight,
                                          low_res=low_res, **({} if preset == "baseline" else {"h": dcb}))
    inputs = make_inputs(seed, n, b, h, w, dtype, holes, far)
    fused = run("fused", layout, stacked, *inputs, cfg, use_init)
    plain = run("autograd", "contiguous", stacked, *inputs, cfg, use_init)
    assert fused[0].total.dtype == plain[0].total.dtype == torch.float32
    for part in ("total", "init", "clip", "full"):
        torch.testing.assert_close(getattr(fused[0], part), getattr(plain[0], part), rtol=1e-5, atol=1e-6)
    close(fused[1], plain[1], dtype)
    close(fused[2], plain[2], dtype, ties(inputs[0], inputs[2], inputs[3], cfg, use_init))
    close(fused[3], plain[3], dtype)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_sequence_loss_any_layout(layout):
    gt, valid, _, preds, *_ = make_inputs(1, 3, 2, 9, 14, torch.float32, True, True)
    leaf, view = laid_out(preds, layout)
    ref = preds.clone().requires_grad_()
    a = sequence_loss(view(leaf), gt, valid, implementation="fused")
    c = sequence_loss(ref, gt, valid, implementation="autograd")
    torch.testing.assert_close(a, c, rtol=1e-6, atol=0)
    a.backward()
    c.backward()
    torch.testing.assert_close(view(leaf.grad), ref.grad)


# ----------------------------------------------------------------------------
# where the fused Functions cannot serve, "auto" takes the plain formulation
# ----------------------------------------------------------------------------
def small_case(dtype=torch.float32):
    gt, valid, init, preds, prevs, deltas = make_inputs(7, 3, 2, 8, 16, dtype, True, True)
    return gt, valid, init, preds, prevs, deltas


CFG = StepwiseConfig.paper("igev_stereo")


def total(preds, gt, valid, init, prevs, deltas, impl="auto", cfg=CFG):
    return stepwise_loss(preds, gt, valid, init=init, prevs=prevs, deltas=deltas, config=cfg,
                         implementation=impl).total


def test_torch_func_grad_uses_the_plain_path():
    gt, valid, init, preds, prevs, deltas = small_case()
    p = preds.clone().requires_grad_()
    total(p, gt, valid, init, prevs, deltas, "fused").backward()
    got = torch.func.grad(lambda x: total(x, gt, valid, init, prevs, deltas))(preds)
    torch.testing.assert_close(got, p.grad, rtol=1e-5, atol=1e-8)
    with pytest.raises(ValueError, match="torch.func"):
        torch.func.grad(lambda x: total(x, gt, valid, init, prevs, deltas, "fused"))(preds)


def test_double_backward_matches_plain_path():
    gt, valid, init, preds, prevs, deltas = small_case()
    results = []
    for impl in ("auto", "autograd"):
        xs = [init.clone().requires_grad_(), preds.clone().requires_grad_(), deltas.clone().requires_grad_()]
        loss = total(xs[1], gt, valid, xs[0], prevs, xs[2], impl)
        first = torch.autograd.grad(loss, xs, create_graph=True)
        penalty = sum((g ** 2).sum() for g in first)
        penalty.backward()
        results.append([x.grad for x in xs] + [g.detach() for g in first])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-9)
    assert torch.count_nonzero(results[0][0]) > 0  # the SmoothL1 init term has a second derivative


def test_forward_mode_ad_uses_the_plain_path():
    gt, valid, init, preds, prevs, deltas = small_case()
    tangent = torch.randn_like(preds)
    p = preds.clone().requires_grad_()
    total(p, gt, valid, init, prevs, deltas).backward()
    with fwAD.dual_level():
        loss = total(fwAD.make_dual(preds, tangent), gt, valid, init, prevs, deltas)
        jvp = fwAD.unpack_dual(loss).tangent
    torch.testing.assert_close(jvp, (p.grad * tangent).sum(), rtol=1e-5, atol=1e-7)


class Tagged(torch.Tensor):
    """A trivial tensor subclass (as tensor-parallel or masked-tensor wrappers are)."""


def test_tensor_subclass_uses_the_plain_path():
    gt, valid, init, preds, prevs, deltas = small_case()
    sub = preds.clone().as_subclass(Tagged).requires_grad_()
    ref = preds.clone().requires_grad_()
    a = total(sub, gt, valid, init, prevs, deltas)
    b = total(ref, gt, valid, init, prevs, deltas, "fused")
    torch.testing.assert_close(a.as_subclass(torch.Tensor), b, rtol=1e-6, atol=0)
    a.backward()
    b.backward()
    torch.testing.assert_close(sub.grad.as_subclass(torch.Tensor), ref.grad)


def test_retain_graph_works_with_the_autograd_path():
    gt, valid, init, preds, prevs, deltas = small_case()
    p = preds.clone().requires_grad_()
    loss = total(p, gt, valid, init, prevs, deltas, "autograd")
    loss.backward(retain_graph=True)
    first = p.grad.clone()
    loss.backward()
    torch.testing.assert_close(p.grad, 2 * first)


def test_implementation_is_checked():
    gt, valid, init, preds, prevs, deltas = small_case()
    with pytest.raises(ValueError, match="implementation must be one of"):
        total(preds, gt, valid, init, prevs, deltas, "cuda")


def gradcheck_case(dcb: bool):
    """float64 inputs where every detached quantity (segmented targets, DCB
    weights) is locally constant, so finite differences see the same function
    autograd differentiates: predictions within the step span of gt, and with
    DCB residuals below the weight cap's threshold (w = max_weight)."""
    g = torch.Generator().manual_seed(3)
    b, n, h, w = 1, 2, 8, 16
    gt = (torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 40 + 5)
    valid = torch.rand(b, 1, h, w, generator=g) > 0.25
    noise = 0.3 if dcb else 5.0
    init = gt + (torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 2 - 1) * noise
    preds = torch.stack([gt + (torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 2 - 1) * noise
                         for _ in range(n)])
    prevs = torch.rand(n, b, 1, h // 4, w // 4, generator=g, dtype=torch.float64) * 8
    gt_low, _ = downsample_disparity(gt, (h // 4, w // 4), mode="bilinear")
    target = torch.clamp(gt_low.double() - prevs, -3.0, 3.0)
    deltas = target + (torch.rand(target.shape, generator=g, dtype=torch.float64) * 2 - 1) * (0.3 if dcb else 2.0)
    cfg = StepwiseConfig.paper("igev_stereo", h=0.5 if dcb else None)
    return gt, valid, init, preds, prevs, deltas, cfg


@pytest.mark.parametrize("dcb", [False, True])
def test_plain_path_passes_gradcheck_in_float64(dcb):
    gt, valid, init, preds, prevs, deltas, cfg = gradcheck_case(dcb)
    xs = (init.requires_grad_(), preds.requires_grad_(), deltas.requires_grad_())
    loss = total(*xs[1:2], gt, valid, xs[0], prevs, xs[2], "auto", cfg)
    assert loss.dtype == torch.float64  # "auto" took the plain path for float64
    for impl in ("auto", "autograd"):
        assert torch.autograd.gradcheck(lambda i, p, d: total(p, gt, valid, i, prevs, d, impl, cfg), xs)
        assert torch.autograd.gradgradcheck(lambda i, p, d: total(p, gt, valid, i, prevs, d, impl, cfg), xs)


# ----------------------------------------------------------------------------
# CB losses: non-finite targets where the mask excludes them, or without a mask
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("loss_fn", [cb_l1_loss, cb_smooth_l1_loss])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_cb_losses_ignore_nonfinite_targets(loss_fn, bad):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 1, 4, 5, generator=g) * 3
    gt = torch.rand(2, 1, 4, 5, generator=g) * 3
    gt[0, 0, 0, 0] = bad
    v = torch.ones_like(gt, dtype=torch.bool)
    v[0, 0, 0, 0] = False
    v[1, 0, 2, 2] = False
    clean = torch.where(torch.isfinite(gt), gt, torch.zeros(()))
    for valid, sel in ((v, v.clone()), (None, torch.isfinite(gt))):  # masked out, or no mask at all
        a = x.clone().requires_grad_()
        ref = x.clone().requires_grad_()
        out = loss_fn(a, gt, valid=valid)
        expect = loss_fn(ref[sel], clean[sel])
        torch.testing.assert_close(out, expect)
        out.backward()
        expect.backward()
        assert torch.isfinite(a.grad).all()
        torch.testing.assert_close(a.grad, ref.grad)
        none = loss_fn(x, gt, valid=valid, reduction="none")
        assert torch.isfinite(none).all() and (none[~sel] == 0).all()
    wf = torch.full_like(gt, 4.0)
    wf[1, 0, 2, 2] = math.nan  # a NaN weight residual at an excluded pixel
    a = x.clone().requires_grad_()
    loss_fn(a, gt, valid=v, weight_from=wf).backward()
    assert torch.isfinite(a.grad).all()
