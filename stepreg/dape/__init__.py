"""DAPE: domain adaptation based on pre-trained edges (Xiao & Zhao): the edge estimator
(:class:`EdgeEstimator`, trained with :func:`edge_estimator_loss` or
:func:`edge_estimator_bce_loss` against :func:`edge_target`, the thresholded :func:`prewitt`),
the pseudo-label background (:func:`background_mask`), the sparsified ground truth
(:func:`sparsify`) and the edge-aware fine-tuning term (:func:`edge_aware_loss`). The three
steps and every difference from the authors' code: docs/dape.md.

Disparities are positive, in full-resolution pixels; every loss computes in float32 with
``torch.where`` masks and gives 0, not NaN, on an empty mask.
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
