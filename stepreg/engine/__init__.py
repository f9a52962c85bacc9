"""The engine: what the programs do, as functions over the core, the data and the
models — one training step and one fit loop over a :class:`TrainConfig`, the run
around it (processes, signals, progress, resume, checkpoints), objectives by name, the
upstream recipe, deterministic data streams, checkpoints and RNG state, prediction,
evaluation, pictures and DAPE's pseudo labels.

The engine is the optional training layer: ``import stepreg`` does not load it, and what
it needs beyond torch and numpy (Pillow, scikit-image for the synthetic photos, tqdm,
TensorBoard) comes with ``pip install 'stepreg[train]'``, each imported where it is used.

Layering: the engine imports :mod:`stepreg` (core), :mod:`stepreg.data` and
:mod:`stepreg.adapters` (models); the programs (``examples/``, ``benchmarks/``,
:mod:`stepreg.cli`) import the engine. Nothing below imports it. See ARCHITECTURE.md.

* models: :func:`build_model`, :func:`prepare_model`, :func:`restore_weights`,
  :func:`restore_with_estimator`, :func:`load_model` (any checkpoint → model + SRU +
  edge estimator), :func:`load_estimator`;
* objectives: :func:`build_objective` → :class:`Objective` (names in
  :data:`stepreg.engine.objectives.OBJECTIVES`);
* recipe: :func:`build_optimizer` (AdamW + OneCycleLR), :func:`freeze_bn`,
  :func:`eval_mode`, :func:`select_device`, :func:`autocast`, :func:`make_scaler`;
* one step and the loop: :class:`TrainConfig`, :class:`TrainingModule`,
  :func:`compute_losses`, :func:`train_step`, :func:`fit` (hooks after every step;
  :class:`LossLog`);
* a training run: :class:`TrainingRun` with :class:`RunOptions`, :class:`Processes`
  (torchrun, the process group), :class:`StopFlag` (SIGINT / SIGTERM),
  :class:`Progress` (the progress reporter), :class:`ResumeRules` (and
  :func:`stepreg.engine.run.fast_forward`);
* data: :func:`build_dataset`, :func:`training_sets`, :func:`build_augmentor`,
  :func:`holdout_split`, :class:`TrainingSet`, :class:`StepBatchSampler` (names of the
  datasets in :mod:`stepreg.engine.data`);
* state: :func:`save_checkpoint` (atomic), :func:`load_training_checkpoint`,
  :func:`training_state`, :func:`restore_training_state`, :func:`seed_everything`,
  :func:`parameter_digest`, :func:`config_dict`;
* program outputs: :class:`UserError` and :func:`run_program` (one line, exit 2),
  :class:`OutputFolder` (a run holds its folder), :func:`write_json`, :class:`AppendLog`;
* inference: :func:`predict`, :func:`predict_edge`, :func:`evaluate`;
  pictures: :func:`colorize_disparity`, :func:`colorize_error`, :func:`colorize_edge`,
  :func:`save_visuals`, :func:`format_table`;
* DAPE step 2: :func:`generate_pseudo_labels`, :func:`label_dataset`, :func:`label_quality`.

Constants (dataset, objective, amp and estimator-loss names), result types
(``FitResult``, ``EvalResult``, ``LoadedModel``, ``PseudoLabelSummary``) and helpers
the programs share live in the submodules, e.g. :data:`stepreg.engine.data.DATASETS`.
"""
from .config import TrainConfig
from .data import StepBatchSampler, TrainingSet, build_augmentor, build_dataset, holdout_split, training_sets
from .evaluate import evaluate
from .fit import LossLog, fit
from .models import build_model, load_estimator, load_model, prepare_model, restore_weights, restore_with_estimator
from .objectives import Objective, build_objective
from .outputs import AppendLog, OutputFolder, UserError, run_program, write_json
from .predict import predict, predict_edge
from .pseudo_labels import generate_pseudo_labels, label_dataset, label_quality
from .recipe import autocast, build_optimizer, eval_mode, freeze_bn, make_scaler, select_device
from .run import Processes, Progress, ResumeRules, RunOptions, StopFlag, TrainingRun
from .state import (config_dict, load_training_checkpoint, parameter_digest, restore_training_state, save_checkpoint,
                    seed_everything, training_state)
from .step import NonFiniteLossError, StepResult, TrainingModule, compute_losses, train_step
from .visuals import colorize_disparity, colorize_edge, colorize_error, format_table, save_visuals

__all__ = [
    # models and objectives
    "build_model", "prepare_model", "restore_weights", "restore_with_estimator", "load_model", "load_estimator",
    "Objective", "build_objective",
    # recipe
    "build_optimizer", "freeze_bn", "eval_mode", "select_device", "autocast", "make_scaler",
    # one step and the loop
    "TrainConfig", "TrainingModule", "compute_losses", "StepResult", "NonFiniteLossError", "train_step",
    "fit", "LossLog",
    # a training run
    "TrainingRun", "RunOptions", "Processes", "StopFlag", "Progress", "ResumeRules",
    # data
    "build_dataset", "training_sets", "build_augmentor", "holdout_split", "TrainingSet", "StepBatchSampler",
    # state
    "seed_everything", "save_checkpoint", "load_training_checkpoint", "training_state", "restore_training_state",
    "parameter_digest", "config_dict",
    # program outputs and errors
    "UserError", "run_program", "OutputFolder", "write_json", "AppendLog",
    # inference and pictures
    "predict", "predict_edge", "evaluate",
    "colorize_disparity", "colorize_error", "colorize_edge", "save_visuals", "format_table",
    # DAPE step 2
    "generate_pseudo_labels", "label_dataset", "label_quality",
]
