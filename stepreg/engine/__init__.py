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

What a user calls is here (``stepreg.engine.__all__``): :func:`build_model`, :func:`load_model`
(any checkpoint → model + SRU + edge estimator), :func:`build_objective`, :class:`TrainConfig`,
:class:`TrainingModule`, :func:`train_step`, :func:`fit`, :func:`build_dataset`, :func:`predict`,
:func:`predict_edge`, :func:`evaluate`, :func:`generate_pseudo_labels`. The programs' machinery
has one home each, imported from there: :mod:`.models` (``prepare_model``, ``restore_weights``,
...), :mod:`.recipe` (``build_optimizer``, ``freeze_bn``, ``eval_mode``, ``autocast``, ...),
:mod:`.step`, :mod:`.fit` (``LossLog``), :mod:`.run` (``TrainingRun``, ``RunOptions``,
``Processes``, ``StopFlag``, ``ResumeRules``), :mod:`.progress` (``Reporter``, ``Progress``), :mod:`.data` (``TrainingSet``,
``StepBatchSampler``, ...), :mod:`.state` (checkpoints, RNG, ``seed_everything``),
:mod:`.outputs` (``UserError``, ``run_program``, ``OutputFolder``, ...), :mod:`.visuals`,
:mod:`.pseudo_labels` (``label_dataset``, ``label_quality``).

Constants (dataset, objective, amp and estimator-loss names), result types
(``FitResult``, ``EvalResult``, ``LoadedModel``, ``PseudoLabelSummary``) and helpers
the programs share live in the submodules, e.g. :data:`stepreg.engine.data.DATASETS`.
"""
from . import data, models, objectives, outputs, progress, pseudo_labels, recipe, run, state, step, visuals  # noqa: F401
from .config import TrainConfig
from .data import build_dataset
from .evaluate import evaluate
from .fit import fit
from .models import build_model, load_model
from .objectives import build_objective
from .predict import predict, predict_edge
from .pseudo_labels import generate_pseudo_labels
from .step import TrainingModule, train_step

__all__ = ["build_model", "load_model", "build_objective", "TrainConfig", "TrainingModule", "train_step", "fit",
           "build_dataset", "predict", "predict_edge", "evaluate", "generate_pseudo_labels"]
