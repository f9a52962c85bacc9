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
  loss  = sum_k c_k * sum_px mscale * w_k * |r_k|,
  dloss/dp_k = c_k * mscale * w_k * sign(r_k),
  and sum_px g_k * r_k = sum_px mscale * w_k * |r_k|, so the loss is a dot product
  of the gradient buffer with the residual.
mscale is 1/(number of valid pixels) on valid pixels and 0 elsewhere; the ground
truth has been made finite (0) on invalid pixels beforehand, so no NaN or inf can
reach the products.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Tuple

import torch
from torch.autograd.function import once_differentiable


class FullResSpec(NamedTuple):
    span: Optional[float]  # span*m in pixels; None: no segmentation (target = gt)
    h: Optional[float]  # DCB exponent; None: no weight
    max_weight: float
    weight_from_target: bool  # residual to the segmented target (True) or to gt (False)
    coefs: Tuple[float, ...]  # sequence weight of each prediction


# Pixels per sweep block: the four float32 work buffers of one block (4 MB) stay
# in the last-level cache while every prediction passes through them.
CHUNK = 262144


# e = a - clip(a, -s, s) in one pass (the out= overload of the public aten op).
_softshrink = torch.ops.aten.softshrink.out


def _claim(ctx) -> None:
    """The backward passes scale saved gradients in place: allow one call only."""
    if ctx.consumed:
        raise RuntimeError(
            "stepreg's fused loss was back-propagated twice (retain_graph=True); "
            "compute the loss again for a second backward pass"
        )
    ctx.consumed = True


def _flat(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(-1)


class FusedFullResLoss(torch.autograd.Function):
    """loss = FusedFullResLoss.apply(spec, gt, mscale, start, *preds).

    gt, mscale, start: float32 [B,1,H,W] (gt finite, mscale as above, start = the
    disparity before the first prediction, detached). preds: N tensors
    [B,1,H,W] of one dtype, or a single stacked [N,B,1,H,W] tensor. Returns a
    float32 scalar.
    """

    @staticmethod
    def forward(ctx, spec: FullResSpec, gt, mscale, start, *preds):  # type: ignore[override]
        stacked = len(preds) == 1 and preds[0].dim() == 5
        seq: Sequence[torch.Tensor] = preds[0].unbind(0) if stacked else preds
        n = len(seq)
        like = seq[0]
        if stacked:
            grads = [torch.empty_like(preds[0])]
            grad_rows = grads[0].view(n, -1).unbind(0)
        else:
            # One buffer per prediction rather than one stack: allocations of a
            # prediction's size are recycled by the host allocator from call to
            # call, while a stack-sized block is mapped afresh (and page-faulted)
            # every time.
            grads = [torch.empty_like(p) for p in seq]
            grad_rows = [_flat(g) for g in grads]
        gt_f, ms, start_f = _flat(gt), _flat(mscale), _flat(start)
        numel = gt_f.numel()
        blocks = -(-numel // CHUNK)
        chunk = -(-numel // blocks)  # equal blocks
        # All block views made up front (one call per tensor, not one per use).
        pred_blocks = [_flat(p).split(chunk) for p in seq]
        grad_blocks = [g.split(chunk) for g in grad_rows]
        gt_b, ms_b, start_b = gt_f.split(chunk), ms.split(chunk), start_f.split(chunk)
        a_, e_, r_, w_ = gt_f.new_empty(4, chunk).unbind(0)
        dots = []
        segment = spec.span is not None
        weighted = spec.h is not None
        cast = like.dtype != torch.float32
        for b in range(blocks):
            gt_c, ms_c = gt_b[b], ms_b[b]
            size = gt_c.numel()
            a, e, r, w = a_[:size], e_[:size], r_[:size], w_[:size]
            if segment:  # e = how far gt lies beyond the first step from start
                torch.sub(gt_c, start_b[b], out=a)
                _softshrink(a, spec.span, out=e)
            for k in range(n):
                p = pred_blocks[k][b]
                if segment:
                    torch.sub(gt_c, p, out=a)  # a = gt - p
                    torch.sub(e, a, out=r)  # r = p - target
                    _softshrink(a, spec.span, out=e)  # e = a - clip(a): for the next update
                else:
                    torch.sub(p, gt_c, out=r)
                if weighted:
                    torch.abs(r if (spec.weight_from_target or not segment) else a, out=w)
                    if spec.h == 0.5:
                        w.rsqrt_()
                    else:
                        w.pow_(-spec.h)
                    w.clamp_max_(spec.max_weight)
                    torch.sign(r, out=a)  # a is free from here on
                    a.mul_(w)
                else:
                    torch.sign(r, out=a)
                g = grad_blocks[k][b]
                if cast:
                    a.mul_(ms_c)
                    dots.append(torch.dot(a, r))
                    g.copy_(a)
                else:
                    torch.mul(a, ms_c, out=g)
                    dots.append(torch.dot(g, r))
        coefs = torch.tensor(spec.coefs, dtype=torch.float32, device=gt.device)
        ctx.stacked = stacked
        ctx.consumed = False
        ctx.save_for_backward(coefs, *grads)
        return torch.dot(torch.stack(dots).view(blocks, n).sum(0), coefs)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        _claim(ctx)
        coefs, *grads = ctx.saved_tensors
        scale = (coefs * grad_out).to(grads[0].dtype)
        head = (None, None, None, None)
        if ctx.stacked:
            g = grads[0]
            g.mul_(scale.view((-1,) + (1,) * (g.dim() - 1)))
            return head + (g,)
        for g, s in zip(grads, scale.unbind(0)):
            g.mul_(s)
        return head + tuple(grads)


class FusedSmoothL1(torch.autograd.Function):
    """Weighted, masked SmoothL1 terms of N stacked maps, value and gradient in one pass.

    ``loss = FusedSmoothL1.apply(beta, coefs, input, target, inner, outer)``:
    ``sum_k coefs[k] * sum_px outer * SmoothL1_beta(inner * (input - target))``
    over the leading dimension k of ``input`` [N, ...]. ``target``, ``inner``
    (None: 1) and ``outer`` (the mask times 1/count, times any outer weight) are
    constants broadcastable to ``input``. Uses SmoothL1(x) = c·(x − c/2)/beta
    with c = clip(x, −beta, beta), whose derivative is c/beta.
    """

    @staticmethod
    def forward(ctx, beta: float, coefs: Tuple[float, ...], input, target, inner, outer):  # type: ignore[override]
        if inner is None:
            x = input.float() - target
        else:  # the authors' op order: inner·input − inner·target
            x = (input.float() * inner).sub_(target * inner)
        c = torch.clamp(x, -beta, beta)
        x.sub_(c, alpha=0.5)  # x - c/2
        q = c.mul_(outer).mul_(1.0 / beta)  # d loss / d (inner * input)
        n = x.shape[0]
        sums = torch.linalg.vecdot(q.view(n, -1), x.view(n, -1))
        coefs_t = torch.tensor(coefs, dtype=torch.float32, device=x.device)
        grad = q if inner is None else q.mul_(inner)
        ctx.save_for_backward(coefs_t, grad)
        ctx.in_dtype = input.dtype
        ctx.consumed = False
        return torch.dot(sums, coefs_t)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        _claim(ctx)
        coefs, grad = ctx.saved_tensors
        scale = (coefs * grad_out).view((-1,) + (1,) * (grad.dim() - 1))
        return None, None, grad.mul_(scale).to(ctx.in_dtype), None, None, None
