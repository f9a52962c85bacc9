"""Losses: clip-balanced L1/SmoothL1, the plain sequence loss and SR-Stereo's
stepwise objective with its presets. The functions and modules are imported from
:mod:`stepreg` (one path each); this package's ``__all__`` holds the presets' registry.

* :mod:`.clip_balanced`: :func:`cb_l1_loss`, :func:`cb_smooth_l1_loss` and their modules;
* :mod:`.config`: :class:`StepwiseConfig` (every choice of the objective, presets per model);
* :mod:`.sequence`: :func:`sequence_loss` / :class:`SequenceLoss`, the upstream L1 sequence loss;
* :mod:`.stepwise`: :func:`stepwise_loss` / :class:`StepwiseLoss` → :class:`StepwiseLossResult`;
* :mod:`._terms`: the terms both build on (plain autograd; a hand-fused path that bought about
  1 % of a training step is gone: BENCHMARKS.md, "Training and inference steps").

Conventions (docs/losses.md, "Robustness"): positive disparity in pixels, full-resolution maps
in full-resolution pixels, low-resolution ones in low-resolution pixels; float32 inside (float64
for float64 inputs), autocast off; invalid pixels selected away with ``torch.where``; means over
the batch's valid pixels, 0 without any; no host sync. SmoothL1 is the continuous one
(``F.smooth_l1_loss``, beta 1), as the authors' code; the paper prints it without the offset.
"""
from .config import MODEL_DEFAULTS, register_loss_defaults

__all__ = ["MODEL_DEFAULTS", "register_loss_defaults"]
