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


# Pixels per sweep block: the few float32 work buffers of one block (~2 MB) stay
# in cache while every prediction passes through them.
CHUNK = 131072


# e = a - clip(a, -s, s) in one pass (the out= overload of the public aten op).
_softshrink = torch.ops.aten.softshrink.out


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
        grads = torch.empty((n,) + tuple(like.shape), dtype=like.dtype, device=like.device)
        gt_f, ms, start_f = _flat(gt), _flat(mscale), _flat(start)
        numel = gt_f.numel()
        blocks = -(-numel // CHUNK)
        chunk = -(-numel // blocks)  # equal blocks
        # All block views made up front (one call per tensor, not one per use).
        pred_blocks = [_flat(p).split(chunk) for p in seq]
        grad_blocks = [g.split(chunk) for g in grads.view(n, -1).unbind(0)]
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
        ctx.save_for_backward(grads, coefs)
        return torch.dot(torch.stack(dots).view(blocks, n).sum(0), coefs)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        if ctx.consumed:
            raise RuntimeError(
                "stepreg's fused loss was back-propagated twice (retain_graph=True); "
                "compute the loss again for a second backward pass"
            )
        ctx.consumed = True
        grads, coefs = ctx.saved_tensors
        scale = (coefs * grad_out).to(grads.dtype)
        grads.mul_(scale.view((-1,) + (1,) * (grads.dim() - 1)))
        head = (None, None, None, None)
        if ctx.stacked:
            return head + (grads,)
        return head + tuple(grads.unbind(0))
