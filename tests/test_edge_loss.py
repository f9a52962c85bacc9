"""stepreg.dape.edge_estimator_bce_loss: the class-weighted edge-estimator loss option."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stepreg.dape import edge_estimator_bce_loss, edge_target


def _reference(pred, gt, valid, share, max_disp=192.0):
    """Per-pixel loop: share * mean BCE over edge pixels + (1 - share) * mean over the rest."""
    y = edge_target(gt, sharpness=10.0)
    pos, neg = [], []
    for p, t, g, v in zip(pred.flatten().tolist(), y.flatten().tolist(), gt.flatten().tolist(),
                          valid.flatten().tolist()):
        if not v or not abs(g) < max_disp:
            continue
        p = min(max(p, 1e-6), 1 - 1e-6)
        b = -(t * math.log(p) + (1 - t) * math.log(1 - p))
        (pos if t >= 0.5 else neg).append(b)
    mean = lambda xs: sum(xs) / len(xs) if xs else 0.0
    return share * mean(pos) + (1 - share) * mean(neg)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), h=st.integers(3, 9), w=st.integers(3, 9), share=st.floats(0.05, 0.95))
def test_matches_per_pixel_reference(seed, h, w, share):
    g = torch.Generator().manual_seed(seed)
    gt = torch.randint(1, 4, (2, 1, h, w), generator=g).float() * 6.0  # steps of 6 px: real edges
    pred = torch.rand(2, 1, h, w, generator=g)
    valid = torch.rand(2, 1, h, w, generator=g) > 0.2
    got = edge_estimator_bce_loss(pred, gt, valid, positive_share=share)
    assert got.dtype == torch.float32
    assert float(got) == pytest.approx(_reference(pred, gt, valid, share), rel=1e-4, abs=1e-6)


def test_masked_pixels_do_not_leak_and_empty_classes_are_zero():
    gt = torch.full((1, 1, 6, 6), 10.0)
    gt[..., 0, 0] = float("nan")
    gt[..., 5, 5] = 500.0  # beyond max_disp
    pred = torch.full((1, 1, 6, 6), 0.3, requires_grad=True)
    loss = edge_estimator_bce_loss(pred, gt)  # the NaN / too-far pixels are masked out
    loss.backward()
    assert torch.isfinite(loss.detach()) and torch.isfinite(pred.grad).all()
    assert float(pred.grad[0, 0, 0, 0]) == 0.0
    assert float(loss.detach()) > 0
    none = edge_estimator_bce_loss(pred.detach(), gt, torch.zeros(1, 1, 6, 6, dtype=torch.bool))
    assert float(none) == 0.0


def test_positive_share_weights_the_edge_term():
    gt = torch.zeros(1, 1, 8, 8)
    gt[..., 4:] = 20.0  # one vertical step: a band of edge pixels
    pred = torch.full((1, 1, 8, 8), 0.1)  # says "no edge" everywhere: wrong on the edge band
    lo = edge_estimator_bce_loss(pred, gt, positive_share=0.1)
    hi = edge_estimator_bce_loss(pred, gt, positive_share=0.9)
    assert float(hi) > float(lo)
    for bad in (0.0, 1.0, float("nan")):
        with pytest.raises(ValueError):
            edge_estimator_bce_loss(pred, gt, positive_share=bad)
