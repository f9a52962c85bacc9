"""stepreg: SR-Stereo's stepwise-regression objective and DAPE for iterative stereo models.

Core API (all importable from ``stepreg``): ROS targets (:mod:`stepreg.targets`),
DCB and sequence weights (:mod:`stepreg.weights`), the losses
(:mod:`stepreg.losses`), the Stepwise Regression Unit (:mod:`stepreg.sru`) and
the update-block hooks (:mod:`stepreg.hooks`). DAPE: :mod:`stepreg.dape`; data:
:mod:`stepreg.data`; metrics: :mod:`stepreg.metrics`; models and adapters:
:mod:`stepreg.adapters`; training and evaluation (used by the example programs,
imported on demand): :mod:`stepreg.engine` (and :mod:`stepreg.cli`, the shared command-line vocabulary).
"""
from .losses import (
    CBL1Loss,
    CBSmoothL1Loss,
    SequenceLoss,
    StepwiseConfig,
    StepwiseLoss,
    StepwiseLossResult,
    cb_l1_loss,
    cb_smooth_l1_loss,
    sequence_loss,
    stepwise_loss,
)
from .hooks import StepwiseOutput, UpdateReader, UpdateRecorder, attach_update_hook, find_update_blocks
from .metrics import training_metrics
from .sru import StepwiseRegressionUnit
from .targets import clip_targets, downsample_disparity, segment_targets
from .weights import balanced_weight, sequence_weights

__version__ = "0.1.0"

__all__ = [
    "segment_targets",
    "clip_targets",
    "downsample_disparity",
    "balanced_weight",
    "sequence_weights",
    "cb_l1_loss",
    "cb_smooth_l1_loss",
    "CBL1Loss",
    "CBSmoothL1Loss",
    "sequence_loss",
    "SequenceLoss",
    "StepwiseConfig",
    "stepwise_loss",
    "StepwiseLoss",
    "StepwiseLossResult",
    "StepwiseRegressionUnit",
    "UpdateRecorder",
    "UpdateReader",
    "attach_update_hook",
    "find_update_blocks",
    "StepwiseOutput",
    "training_metrics",
]
