"""The engine: what the programs do, as functions over the core, the data and the
models — one training step and one fit loop, objectives by name, the upstream
recipe, deterministic data streams, checkpoints and RNG state, prediction,
evaluation, pictures and DAPE's pseudo labels.

Layering: the engine imports :mod:`stepreg` (core), :mod:`stepreg.data` and
:mod:`stepreg.adapters` (models); the programs (``examples/``, ``benchmarks/``,
:mod:`stepreg.cli`) import the engine. Nothing below imports it. See ARCHITECTURE.md.

* models: :func:`build_model`, :func:`prepare_model`, :func:`restore_weights`,
  :func:`load_model` (any checkpoint → model + SRU + edge estimator), :func:`load_estimator`;
* objectives: ``OBJECTIVES``, :func:`build_objective` → :class:`Objective`;
* recipe: :func:`build_optimizer` (AdamW + OneCycleLR), :func:`freeze_bn`,
  :func:`eval_mode`, :func:`select_device`, :func:`autocast`, :func:`make_scaler`;
* one step: :class:`TrainingModule`, :func:`compute_losses`, :func:`train_step`;
* the loop: :func:`fit` (hooks after every step; :class:`LossLog`);
* data: :func:`build_dataset`, :func:`build_augmentor`, :func:`holdout_split`,
  :class:`TrainingSet`, :class:`StepBatchSampler`, :func:`derive_seed`;
* state: :func:`save_checkpoint` (atomic), :func:`load_training_checkpoint`,
  :func:`training_state`, :func:`restore_training_state`, RNG capture/restore,
  :func:`seed_everything`, :func:`parameter_digest`;
* program outputs: :class:`UserError` and :func:`run_program` (one line, exit 2),
  :class:`OutputFolder` (a run holds its folder), :func:`write_json`, :class:`AppendLog`,
  :func:`unique_names`;
* inference: :func:`predict`, :func:`predict_edge`, :func:`evaluate`;
  pictures: :func:`colorize_disparity`, :func:`colorize_error`, :func:`colorize_edge`,
  :func:`save_visuals`, :func:`format_table`;
* DAPE step 2: :func:`generate_pseudo_labels` (and its pair-list helpers), :func:`label_dataset`,
  :func:`label_quality`.
"""
from .data import (DATASETS, SPARSE_DATASETS, SPARSIFY_MODES, SYNTHETIC, StepBatchSampler, TrainingSet,
                   build_augmentor, build_dataset, derive_seed, holdout_split)
from .evaluate import EvalResult, evaluate
from .fit import FitResult, LossLog, fit
from .models import (LoadedModel, build_model, check_finite_weights, check_saved_config, load_estimator, load_model,
                     prepare_model, restore_weights)
from .objectives import OBJECTIVES, Objective, build_objective, check_sru_m
from .outputs import AppendLog, OutputFolder, UserError, describe_os_error, run_program, unique_names, user_errors, write_json
from .predict import predict, predict_edge
from .pseudo_labels import (DIVIS_BY, PseudoLabelSummary, generate_pseudo_labels, label_dataset, label_path, label_quality,
                            pairs_from_globs, read_pairs_file)
from .recipe import AMP_MODES, autocast, build_optimizer, eval_mode, freeze_bn, make_scaler, select_device
from .state import (capture_rng_state, config_dict, load_training_checkpoint, parameter_digest, restore_rng_state,
                    restore_training_state, save_checkpoint, seed_everything, training_state)
from .step import ESTIMATOR_LOSSES, NonFiniteLossError, StepResult, TrainingModule, compute_losses, train_step
from .visuals import TABLE_COLUMNS, colorize_disparity, colorize_edge, colorize_error, format_table, save_visuals

__all__ = [
    # models and objectives
    "build_model", "prepare_model", "restore_weights", "LoadedModel", "load_model", "load_estimator",
    "check_finite_weights", "check_saved_config",
    "OBJECTIVES", "Objective", "build_objective", "check_sru_m",
    # recipe
    "AMP_MODES", "build_optimizer", "freeze_bn", "eval_mode", "select_device", "autocast", "make_scaler",
    # one step and the loop
    "TrainingModule", "compute_losses", "StepResult", "NonFiniteLossError", "train_step", "ESTIMATOR_LOSSES",
    "fit", "FitResult", "LossLog",
    # data
    "DATASETS", "SYNTHETIC", "SPARSE_DATASETS", "SPARSIFY_MODES", "build_dataset", "build_augmentor",
    "holdout_split", "TrainingSet", "StepBatchSampler", "derive_seed",
    # state
    "seed_everything", "capture_rng_state", "restore_rng_state", "save_checkpoint", "load_training_checkpoint",
    "training_state", "restore_training_state", "parameter_digest", "config_dict",
    # program outputs and errors
    "UserError", "run_program", "user_errors", "describe_os_error", "OutputFolder", "write_json", "AppendLog",
    "unique_names",
    # inference and pictures
    "predict", "predict_edge", "evaluate", "EvalResult",
    "colorize_disparity", "colorize_error", "colorize_edge", "save_visuals", "format_table", "TABLE_COLUMNS",
    # DAPE step 2
    "generate_pseudo_labels", "PseudoLabelSummary", "label_path", "pairs_from_globs", "read_pairs_file", "DIVIS_BY",
    "label_dataset", "label_quality",
]
