"""The engine: what the programs do, as functions over the core, the data and the models
(ARCHITECTURE.md, docs/programs.md). ``import stepreg`` does not load it; what it needs
beyond torch and numpy comes with ``pip install 'stepreg[train]'``. ``__all__`` holds what a
user calls; the programs' machinery, constants and result types live in the submodules."""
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
