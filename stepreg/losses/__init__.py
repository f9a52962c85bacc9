"""Losses: clip-balanced L1/SmoothL1 (:mod:`.clip_balanced`), the plain sequence loss
(:mod:`.sequence`), SR-Stereo's stepwise objective (:mod:`.stepwise`) and its presets
(:mod:`.config`), built on the shared terms of :mod:`._terms`. The functions and modules are
imported from :mod:`stepreg` (one path each); this package's ``__all__`` holds the presets'
registry. Conventions (positive disparity in pixels, float32 inside, masks by ``torch.where``,
means over the batch's valid pixels, no host sync): docs/losses.md, "Robustness"."""
from .config import MODEL_DEFAULTS, register_loss_defaults

__all__ = ["MODEL_DEFAULTS", "register_loss_defaults"]
