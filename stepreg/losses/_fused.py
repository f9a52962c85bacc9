"""Fused forward/backward of the full-resolution sequence terms.

One autograd Function computes, for every prediction k, the (optionally
segmented, optionally DCB-weighted) L1 term and its gradient in a single sweep
over the predictions, update by update, reusing a few pre-allocated per-image
buffers so that each intermediate stays in cache. The gradient is written once
into a buffer laid out like the predictions; backward only scales it by the
incoming gradient, in place. Autograd would instead keep several full
prediction stacks alive (residuals, weights, masks) and sweep memory many more
times.

Identities used (a_k = gt - p_k, prev = p_{k-1}, s = span*m, all detached but p_k):
  r_k   = p_k - (prev + clip(gt - prev, -s, s)) = e_{k-1} - a_k,
  e_k   = a_k - clip(a_k, -s, s) = softshrink(a_k, s)  (how far gt lies beyond the step),
  loss  = sum_k c_k / count * sum_valid w_k * |r_k|,
  dloss/dp_k = c_k / count * w_k * sign(r_k) on valid pixels, 0 elsewhere,
  and sum_px g_k * r_k = sum_px w_k * |r_k| for g_k = w_k * sign(r_k), so each
  term is a dot product of the (unscaled) gradient buffer with the residual;
  backward scales the buffer by c_k / count (times the incoming gradient).
The ground truth has been made finite (0) on invalid pixels beforehand. The
predictions (and start) may hold anything off the mask, NaN and inf included: a_k
(r_k without segmentation) is zeroed there by :func:`_keep_`, a bitwise AND with
the mask's bits (unlike a multiplication by a 0/1 mask it turns NaN and inf into 0;
it is the cheapest elementwise op here, ~1/10 of ``torch.where`` with a bool
condition on CPU), so r_k = 0 and g_k = 0 off the mask and no NaN or inf reaches
the loss or the gradient; the mask needs no other pass. An empty batch or image
(no pixels) gives a zero loss and empty gradients.

Every sweep reads its inputs in logical (row-major) order whatever their
strides, and writes gradients into buffers it allocates contiguous: any layout
(transposed, channels-last, sliced views) gives the numbers of a contiguous copy.

Beside each Function is its plain autograd formulation (:func:`full_res_plain`,
:func:`smooth_l1_plain`): the reference the tests compare the sweeps with, the
path :func:`stepreg.stepwise_loss` takes where a hand-written Function cannot
serve (``torch.compile``, ``torch.func`` transforms, forward-mode AD, tensor
subclasses, float64), and what the Functions' backward re-runs when a
differentiable gradient is asked for (``create_graph=True``).
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from ..weights import balanced_weight

__all__ = [
    "FullResSpec",
    "FusedFullResLoss",
    "FusedSmoothL1",
    "full_res_plain",
    "smooth_l1_plain",
    "IMPLEMENTATIONS",
    "fused_unavailable",
    "use_fused",
]


class FullResSpec(NamedTuple):
    span: Optional[float]  # span*m in pixels; None: no segmentation (target = gt)
    h: Optional[float]  # DCB exponent; None: no weight
    max_weight: float
    weight_from_target: bool  # residual to the segmented target (True) or to gt (False)
    coefs: Tuple[float, ...]  # sequence weight of each prediction


# Pixels per sweep block: the four float32 work buffers of one block (4 MB) stay
# in the last-level cache while every prediction passes through them.
CHUNK = 262144

IMPLEMENTATIONS = ("auto", "fused", "autograd")

# e = a - clip(a, -s, s) in one pass (the out= overload of the public aten op).
_softshrink = torch.ops.aten.softshrink.out
_PLAIN_TYPES = (torch.Tensor, torch.nn.Parameter)


# --------------------------------------------------------------------------- which path
def fused_unavailable(tensors: Sequence[Optional[torch.Tensor]]) -> Optional[str]:
    """Why the hand-written Functions cannot serve these inputs here, or None.

    They cannot run under ``torch.compile`` tracing (the compiler fuses the
    plain formulation itself), inside ``torch.func`` transforms (no
    ``setup_context``/vmap rule), with forward-mode AD tangents (no ``jvp``), on
    tensor subclasses (their ``__torch_function__`` would not see the sweep's
    in-place writes), or for float64 inputs (the sweep computes in float32).
    """
    if torch.compiler.is_compiling():
        return "torch.compile is tracing"
    if torch._C._are_functorch_transforms_active():
        return "a torch.func transform is active"
    forward_ad = getattr(torch.autograd.forward_ad, "_current_level", -1) >= 0
    for t in tensors:
        if t is None:
            continue
        if type(t) not in _PLAIN_TYPES:
            return f"a tensor subclass ({type(t).__name__}) is among the inputs"
        if t.dtype == torch.float64:
            return "the inputs are float64"
        if forward_ad and torch.autograd.forward_ad.unpack_dual(t).tangent is not None:
            return "forward-mode AD tangents are attached"
    return None


def use_fused(implementation: str, tensors: Sequence[Optional[torch.Tensor]]) -> bool:
    """``implementation``: ``"auto"`` (the fused sweep where it can serve, else
    the plain autograd formulation), ``"fused"`` (raise where it cannot) or
    ``"autograd"`` (always the plain formulation)."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    if implementation == "autograd":
        return False
    reason = fused_unavailable(tensors)
    if reason is None:
        return True
    if implementation == "fused":
        raise ValueError(f"implementation='fused' cannot run here: {reason}; use 'auto' or 'autograd'")
    return False


def compute_dtype(*tensors: Optional[torch.Tensor]) -> torch.dtype:
    """float64 when any input is float64, else float32 (half inputs are computed in float32)."""
    return torch.float64 if any(t is not None and t.dtype == torch.float64 for t in tensors) else torch.float32


def _claim(ctx) -> None:
    """The backward passes scale their gradient buffers in place and hand them to
    autograd: allow one call only."""
    if ctx.consumed:
        raise RuntimeError(
            "stepreg's fused loss was back-propagated twice (retain_graph=True); "
            "compute the loss again for a second backward pass, or pass implementation='autograd'"
        )
    ctx.consumed = True


def _keep_bits(mask: torch.Tensor) -> torch.Tensor:
    """int32 bits of a bool mask for :func:`_keep_`: all ones (-1) where it holds, 0 elsewhere."""
    return mask.view(torch.uint8).to(torch.int32).neg_()  # via uint8: a faster cast than from bool


def _keep_(x: torch.Tensor, bits: torch.Tensor) -> torch.Tensor:
    """``x`` (float32, written in place) where ``bits`` (:func:`_keep_bits`, broadcastable
    to ``x``) is -1 and +0.0 where it is 0: ``torch.where(mask, x, 0)`` as a bitwise AND.
    NaN and inf become 0 too, which a multiplication by the mask would not give."""
    x.view(torch.int32).bitwise_and_(bits)
    return x


def _rows(x: torch.Tensor, n: int) -> torch.Tensor:
    """``x`` viewed as ``[n, -1]``, also when it holds no elements (where -1 is ambiguous)."""
    return x.view(n, x.numel() // n if n else 0)


def _flat(x: torch.Tensor) -> torch.Tensor:
    """x as a 1-D tensor in logical (row-major) order: a view when x is contiguous, else a copy."""
    return x.reshape(-1)


def _contiguous_empty(x: torch.Tensor) -> torch.Tensor:
    """An uninitialised buffer of x's shape and dtype, always contiguous (row-major)."""
    return torch.empty(x.shape, dtype=x.dtype, device=x.device)


def _differentiable_grads(plain_loss, inputs: Sequence[torch.Tensor], needs: Sequence[bool], grad_out):
    """Gradients with a graph (``create_graph=True``): re-run the plain formulation
    on the saved inputs and differentiate it, so that double backward is exact."""
    wanted = [x for x, need in zip(inputs, needs) if need]
    if not wanted:
        return [None] * len(inputs)
    with torch.enable_grad():
        got = iter(torch.autograd.grad(plain_loss(), wanted, grad_out, create_graph=True, allow_unused=True))
    return [next(got) if need else None for need in needs]


# --------------------------------------------------------------------------- full resolution
def full_res_plain(spec: FullResSpec, gt, mask, inv_count, start, seq: Sequence[torch.Tensor]) -> torch.Tensor:
    """Plain autograd formulation of :class:`FusedFullResLoss`:
    ``sum_k coefs[k] * inv_count * sum_valid w_k * |p_k - target_k|``.

    ``gt`` finite, ``mask`` bool, ``inv_count`` a 0-dim tensor, ``start`` the
    disparity before the first prediction (detached), ``seq`` the N
    predictions [B,1,H,W]. Computed in :func:`compute_dtype` of the predictions.
    Each prediction enters through ``torch.where(mask, p, gt)``: off the mask it
    may hold anything (NaN, inf) and still gets an exact zero gradient.
    """
    dtype = compute_dtype(*seq)
    gt, start = gt.to(dtype), start.to(dtype)
    total = torch.zeros((), dtype=dtype, device=gt.device)
    zero = torch.zeros((), dtype=dtype, device=gt.device)
    prev = torch.where(mask, start, gt)
    for coef, p in zip(spec.coefs, seq):
        p = torch.where(mask, p.to(dtype), gt)
        target = gt if spec.span is None else prev + torch.clamp(gt - prev, -spec.span, spec.span)
        r = p - target
        elt = r.abs()
        if spec.h is not None:
            residual = r if (spec.weight_from_target or spec.span is None) else gt - p
            elt = balanced_weight(residual, spec.h, spec.max_weight).to(dtype) * elt
        total = total + coef * torch.where(mask, elt, zero).sum() * inv_count.to(dtype)
        prev = p.detach()
    return total


class FusedFullResLoss(torch.autograd.Function):
    """loss = FusedFullResLoss.apply(spec, gt, mask, inv_count, start, *preds).

    gt, start: float32 [B,1,H,W] (gt finite on every pixel, start = the
    disparity before the first prediction, detached); mask: bool [B,1,H,W];
    inv_count: 0-dim float32, 1/(number of valid pixels). preds: N tensors
    [B,1,H,W] of one dtype, or a single stacked [N,B,1,H,W] tensor, of any
    strides; off the mask they (and start) may hold anything. Returns a float32
    scalar; equals :func:`full_res_plain`.
    """

    @staticmethod
    def forward(ctx, spec: FullResSpec, gt, mask, inv_count, start, *preds):  # type: ignore[override]
        stacked = len(preds) == 1 and preds[0].dim() == 5
        seq: Sequence[torch.Tensor] = preds[0].unbind(0) if stacked else preds
        n = len(seq)
        like = seq[0]
        keep = _keep_bits(mask)
        if stacked:
            grads = [_contiguous_empty(preds[0])]
            grad_rows = _rows(grads[0], n).unbind(0)
        else:
            # One buffer per prediction rather than one stack: allocations of a
            # prediction's size are recycled by the host allocator from call to
            # call, while a stack-sized block is mapped afresh (and page-faulted)
            # every time.
            grads = [_contiguous_empty(p) for p in seq]
            grad_rows = [g.view(-1) for g in grads]
        gt_f, start_f, keep_f = _flat(gt), _flat(start), _flat(keep)
        numel = gt_f.numel()
        blocks = -(-numel // CHUNK)  # 0 for an empty batch or image: no sweep, a zero loss
        chunk = -(-numel // blocks) if blocks else 1  # equal blocks
        # All block views made up front (one call per tensor, not one per use).
        pred_blocks = [_flat(p).split(chunk) for p in seq]
        grad_blocks = [g.split(chunk) for g in grad_rows]
        gt_b, start_b, keep_b = gt_f.split(chunk), start_f.split(chunk), keep_f.split(chunk)
        a_, e_, r_, w_ = gt_f.new_empty(4, chunk).unbind(0)
        dots = []
        segment = spec.span is not None
        weighted = spec.h is not None
        cast = like.dtype != torch.float32
        for b in range(blocks):
            gt_c, keep_c = gt_b[b], keep_b[b]
            size = gt_c.numel()
            a, e, r, w = a_[:size], e_[:size], r_[:size], w_[:size]
            if segment:  # e = how far gt lies beyond the first step from start
                _keep_(torch.sub(gt_c, start_b[b], out=a), keep_c)
                _softshrink(a, spec.span, out=e)
            for k in range(n):
                p, g = pred_blocks[k][b], grad_blocks[k][b]
                out = a if cast else g  # the float32 gradient block (r = 0 off the mask: 0 there)
                if segment:
                    _keep_(torch.sub(gt_c, p, out=a), keep_c)  # a = gt - p on the mask, 0 off it
                    torch.sub(e, a, out=r)  # r = p - target
                    _softshrink(a, spec.span, out=e)  # e = a - clip(a): for the next update
                else:
                    _keep_(torch.sub(p, gt_c, out=r), keep_c)
                if weighted:
                    torch.abs(r if (spec.weight_from_target or not segment) else a, out=w)
                    if spec.h == 0.5:
                        w.rsqrt_()
                    else:
                        w.pow_(-spec.h)
                    w.clamp_max_(spec.max_weight)
                    torch.sign(r, out=a)  # a is free from here on
                    torch.mul(a, w, out=out)
                else:
                    torch.sign(r, out=out)
                dots.append(torch.dot(out, r))
                if cast:
                    g.copy_(out)
        # 1/count goes with the sequence weights: into the loss here, into the gradient in backward.
        coefs = torch.tensor(spec.coefs, dtype=torch.float32, device=gt.device).mul_(inv_count)
        ctx.stacked = stacked
        ctx.consumed = False
        ctx.spec = spec
        # The gradient buffers are the Function's own intermediates (scaled in
        # place by backward), so they live on ctx; the inputs are saved for a
        # differentiable backward.
        ctx.coefs, ctx.grads = coefs, grads
        ctx.save_for_backward(gt, mask, inv_count, start, *preds)
        if not dots:  # no pixels
            return coefs.new_zeros(())
        return torch.dot(torch.stack(dots).view(blocks, n).sum(0), coefs)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        head = (None, None, None, None, None)
        if torch.is_grad_enabled():  # create_graph=True: gradients that can be differentiated again
            gt, mask, inv_count, start, *preds = ctx.saved_tensors
            seq = preds[0].unbind(0) if ctx.stacked else preds
            plain = lambda: full_res_plain(ctx.spec, gt, mask, inv_count, start, seq)  # noqa: E731
            return head + tuple(_differentiable_grads(plain, preds, ctx.needs_input_grad[5:], grad_out))
        _claim(ctx)
        grads, ctx.grads = ctx.grads, None  # handed to autograd: ctx keeps no reference
        scale = (ctx.coefs * grad_out).to(grads[0].dtype)
        if ctx.stacked:
            g = grads[0]
            g.mul_(scale.view((-1,) + (1,) * (g.dim() - 1)))
            return head + (g,)
        for g, s in zip(grads, scale.unbind(0)):
            g.mul_(s)
        return head + tuple(grads)


# --------------------------------------------------------------------------- SmoothL1 terms
def smooth_l1_plain(beta: float, coefs: Sequence[float], input, target, inner, outer, select) -> torch.Tensor:
    """Plain autograd formulation of :class:`FusedSmoothL1`:
    ``sum_k coefs[k] * sum_px outer * SmoothL1_beta(inner*input − inner*target)``
    (``inner`` None: 1) over the pixels where ``select`` holds; the others are
    selected away with ``torch.where`` on the way in (zero gradient, whatever
    ``input`` holds there) and out (whatever ``target``, ``inner`` and ``outer``
    hold there). Computed in :func:`compute_dtype` of ``input``."""
    dtype = compute_dtype(input)
    x = torch.where(select, input.to(dtype), target.to(dtype))
    target, outer = target.to(dtype), outer.to(dtype)
    if inner is not None:
        inner = inner.to(dtype)
        elt = F.smooth_l1_loss(inner * x, (inner * target).expand_as(x), reduction="none", beta=beta)
    else:
        elt = F.smooth_l1_loss(x, target.expand_as(x), reduction="none", beta=beta)
    sums = torch.where(select, outer * elt, torch.zeros((), dtype=dtype, device=x.device))
    sums = _rows(sums.contiguous(), x.shape[0]).sum(1)
    return torch.dot(sums, torch.tensor(coefs, dtype=dtype, device=x.device))


class FusedSmoothL1(torch.autograd.Function):
    """Weighted, masked SmoothL1 terms of N stacked maps, value and gradient in one pass.

    ``loss = FusedSmoothL1.apply(beta, coefs, input, target, inner, outer, select)``:
    ``sum_k coefs[k] * sum_px outer * SmoothL1_beta(inner * (input - target))``
    over the leading dimension k of ``input`` [N, ...] (any strides) and the
    pixels where the bool ``select`` holds. ``target``, ``inner`` (None: 1),
    ``outer`` (1/count, times any outer weight) and ``select`` are constants
    broadcastable to ``input``; off ``select`` every input may hold anything
    (NaN, inf): the difference, the gradient and its products are zeroed there
    with :func:`_keep_`. Uses
    SmoothL1(x) = c·(x − c/2)/beta with c = clip(x, −beta, beta), whose
    derivative is c/beta. Equals :func:`smooth_l1_plain`.
    """

    @staticmethod
    def forward(ctx, beta: float, coefs: Tuple[float, ...], input, target, inner, outer, select):  # type: ignore[override]
        if inner is None:
            x = input.float() - target
        else:  # the authors' op order: inner·input − inner·target
            x = (input.float() * inner).sub_(target * inner)
        keep = _keep_bits(select)
        x = _keep_(x.contiguous(), keep)
        c = torch.clamp(x, -beta, beta)
        x.sub_(c, alpha=0.5)  # x - c/2
        q = _keep_(c.mul_(outer).mul_(1.0 / beta), keep)  # d loss / d (inner * input)
        n = x.shape[0]
        sums = torch.linalg.vecdot(_rows(q, n), _rows(x, n))
        coefs_t = torch.tensor(coefs, dtype=torch.float32, device=x.device)
        grad = q if inner is None else _keep_(q.mul_(inner), keep)
        ctx.coefs_t, ctx.grad = coefs_t, grad  # own intermediates, scaled in place by backward
        ctx.save_for_backward(input, target, inner, outer, select)
        ctx.beta, ctx.coefs = beta, coefs
        ctx.in_dtype = input.dtype
        ctx.consumed = False
        return torch.dot(sums, coefs_t)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        if torch.is_grad_enabled():  # create_graph=True
            input, target, inner, outer, select = ctx.saved_tensors
            plain = lambda: smooth_l1_plain(ctx.beta, ctx.coefs, input, target, inner, outer, select)  # noqa: E731
            (g,) = _differentiable_grads(plain, (input,), ctx.needs_input_grad[2:3], grad_out)
            return None, None, g, None, None, None, None
        _claim(ctx)
        grad, ctx.grad = ctx.grad, None
        scale = (ctx.coefs_t * grad_out).view((-1,) + (1,) * (grad.dim() - 1))
        return None, None, grad.mul_(scale).to(ctx.in_dtype), None, None, None, None
