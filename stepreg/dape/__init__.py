"""DAPE (Xiao & Zhao): the edge estimator, its losses, the pseudo-label background, the
sparsified ground truth and the edge-aware fine-tuning term (the steps: docs/dape.md).
Disparities are positive, in full-resolution pixels; every loss computes in float32 and gives
0, not NaN, on an empty mask.
"""
from __future__ import annotations

from stepreg.edges import edge_target, prewitt

from .estimator import EdgeEstimator, scale_image
from .losses import (EdgeAwareLoss, EdgeEstimatorBCELoss, EdgeEstimatorLoss, background_mask, edge_aware_loss,
                     edge_estimator_bce_loss, edge_estimator_loss)
from .sparsify import sparsify

__all__ = ["prewitt", "edge_target", "EdgeEstimator", "scale_image", "edge_estimator_loss", "edge_estimator_bce_loss",
           "background_mask", "edge_aware_loss", "EdgeEstimatorLoss", "EdgeEstimatorBCELoss", "EdgeAwareLoss",
           "sparsify"]
