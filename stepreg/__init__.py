"""stepreg: SR-Stereo's stepwise-regression objective and DAPE for iterative stereo models.

What a loss user calls is importable from ``stepreg`` (its ``__all__``), each name by that one
path; the subpackages and modules (hooks, losses, dape, data, metrics, adapters, engine, cli)
are listed in ARCHITECTURE.md and the API reference.
"""
from .losses.output import StepwiseOutput
from .losses.clip_balanced import CBL1Loss, CBSmoothL1Loss, cb_l1_loss, cb_smooth_l1_loss
from .losses.check import check_inputs
from .losses.sequence import SequenceLoss, sequence_loss
from .losses.stepwise import StepwiseLoss, StepwiseLossResult, stepwise_loss
from .losses.config import StepwiseConfig
from .metrics import training_metrics
from .sru import StepwiseRegressionUnit
from .targets import clip_targets, segment_targets
from .weights import balanced_weight, sequence_weights

__version__ = "0.1.0"

__all__ = [
    "segment_targets", "clip_targets", "balanced_weight", "sequence_weights",
    "cb_l1_loss", "cb_smooth_l1_loss", "CBL1Loss", "CBSmoothL1Loss",
    "sequence_loss", "SequenceLoss", "StepwiseConfig", "stepwise_loss", "StepwiseLoss", "StepwiseLossResult",
    "StepwiseRegressionUnit", "StepwiseOutput", "training_metrics", "check_inputs",
]
