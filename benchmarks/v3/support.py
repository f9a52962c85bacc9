"""What the studies (v3, v4) share beside the library: bookkeeping (time stamps, the machine, CPU
seconds, atomic text / JSON, Markdown tables) and DAPE's edge estimator trained on a frozen
stereo model (:class:`FrozenPredictions`, :func:`train_estimator`), the DAPE data and the quality
of pseudo labels. Taken over from the v2 experiment grid when it left main (git tag
``studies-v2``); the numbers are the grid's (same seeds, same code paths)."""
from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import hashlib
import json
import os
import platform
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np
import torch

from stepreg import StepwiseOutput, engine
from stepreg.dape import scale_image
from stepreg.engine.fit import LossLog
from stepreg.engine.progress import Progress
from stepreg.data.io import atomic_write

# Scene seeds of the DAPE data (build_dataset adds its own offsets; distinct from every training seed).
ESTIMATOR_SEED = 1000     # source scenes the estimator trains on (never seen by the stereo model)
TARGET_SEED = 3000        # target scenes that are labelled, sparsified and fine-tuned on
F1_THRESHOLDS = tuple(k / 20 for k in range(1, 20))
ESTIMATOR = {"batch": 4, "lr": 2e-3, "label_t": 0.25}  # the v2 grid's estimator settings


# --------------------------------------------------------------------------- bookkeeping
def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def machine() -> Dict[str, Any]:
    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {"cpu": cpu, "cores": os.cpu_count(), "threads": torch.get_num_threads(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (DataLoader workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (:func:`stepreg.data.io.atomic_write`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, text)


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=1, allow_nan=True) + "\n")


def table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------- DAPE data
def estimator_train_set(crop, scenes: int, seed: int) -> engine.data.TrainingSet:
    """The fixed source scenes the estimator trains on (never seen by the stereo model; rendered
    once and kept in memory, as their predictions are)."""
    ds = engine.build_dataset("synthetic", size=tuple(crop), num_samples=scenes, seed=ESTIMATOR_SEED + seed)
    return engine.data.TrainingSet([ds[i] for i in range(len(ds))], augmentor=None, seed=seed)


@functools.lru_cache(maxsize=4)
def target_scenes(crop, scenes: int, seed: int) -> List[Dict[str, Any]]:
    """The target scenes DAPE labels, sparsifies and fine-tunes on (rendered once, kept in memory)."""
    ds = engine.build_dataset("synthetic_target", size=tuple(crop), num_samples=scenes, seed=TARGET_SEED + seed)
    return [ds[i] for i in range(len(ds))]


# --------------------------------------------------------------------------- the estimator
class FrozenPredictions(torch.nn.Module):
    """A training module for :func:`stepreg.engine.fit` that trains only DAPE's edge estimator
    on a frozen stereo model: ``forward(left, right, iters)`` returns the model's test-mode
    prediction (:func:`stepreg.engine.predict` at ``iters`` updates: what
    :func:`stepreg.engine.pseudo_labels.label_dataset` feeds the estimator later) as a one-prediction
    :class:`~stepreg.StepwiseOutput` (no graph) and the estimator's edge map of it. A
    prediction is a pure function of the pair, so it is computed once per scene and looked
    up by the left image's bytes afterwards."""

    def __init__(self, model: torch.nn.Module, estimator: torch.nn.Module, iters: int) -> None:
        super().__init__()
        self.model, self.estimator, self.iters = model, estimator, iters
        self.model.requires_grad_(False)
        self._memo: Dict[bytes, torch.Tensor] = {}
        self.computed = 0

    @staticmethod
    def _key(image: torch.Tensor) -> bytes:
        return hashlib.blake2b(image.detach().cpu().contiguous().numpy().tobytes(), digest_size=16).digest()

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 0):
        keys = [self._key(x) for x in left]
        missing = [i for i, k in enumerate(keys) if k not in self._memo]
        if missing:
            with engine.recipe.eval_mode(self.model):
                pred = engine.predict(self.model, left[missing], right[missing], iters=self.iters)
            for i, p in zip(missing, pred):
                self._memo[keys[i]] = p
            self.computed += len(missing)
        disp = torch.stack([self._memo[k] for k in keys])
        edge = self.estimator(disp, scale_image(left))
        return StepwiseOutput(init=None, preds=[disp], prevs=None, deltas=None, factor=1), edge


def train_estimator(module: FrozenPredictions, dataset, *, config, steps: int, seed: int, train_iters: int,
                    weight_decay: float, extra_steps: int, label: str = "", log_every: int = 50) -> Dict[str, Any]:
    """``steps`` steps of :func:`stepreg.engine.fit` on the estimator's parameters only (the authors'
    loss, the grid's batch and learning rate); returns the training-loss windows and the step cost."""
    cfg = engine.TrainConfig(config, steps, ESTIMATOR["batch"], train_iters, lr=ESTIMATOR["lr"],
                             weight_decay=weight_decay, extra_steps=extra_steps, seed=seed, num_workers=0,
                             estimator_loss="authors", use_edges=False)
    log = LossLog(log_every)
    progress = Progress(steps, every=max(1, steps // 10), label=label)

    def after_step(step: int, res) -> None:
        log(step, res)
        if step == steps:
            log.flush(step)

    done = engine.fit(module, dataset, cfg, params=list(module.estimator.parameters()), hooks=[after_step, progress])
    progress.close()
    rows = [{k: v for k, v in row.items() if k != "skipped"} for row in log.rows]
    return {"train_loss": rows, "steps": done.step, "seconds": done.seconds,
            "seconds_per_step": done.seconds_training / max(done.step, 1),
            "predictions_computed": module.computed}


def label_quality(labels: Path, dataset, t: float) -> Dict[str, Any]:
    """Precision / recall / F1 of the pseudo labels (edge >= ``t``) against the ground truth's edges
    (:func:`stepreg.engine.pseudo_labels.label_quality`), and the best F1 over :data:`F1_THRESHOLDS`."""
    def at(threshold: float) -> Dict[str, float]:
        q = engine.pseudo_labels.label_quality(labels, dataset, t=threshold)
        p, r = q["precision"], q["recall"]
        return {"t": threshold, "precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r > 0 else 0.0}

    curve = [at(x) for x in F1_THRESHOLDS]
    return {**at(t), "best_f1": max(curve, key=lambda row: row["f1"]), "curve": curve}


def estimator_and_labels(model: torch.nn.Module, inputs: str, seed: int, work: Path, *, crop, estimator_steps: int,
                         estimator_scenes: int, target_count: int, train_iters: int, weight_decay: float,
                         extra_steps: int, model_name: str = "raft_stereo", label: str = ""):
    """DAPE's edge estimator (``EdgeEstimator(inputs)``) trained with the authors' loss on the frozen
    ``model`` over the seed's fixed source scenes, then its pseudo labels for the seed's target
    scenes (:func:`stepreg.engine.pseudo_labels.label_dataset` under ``work/target``) and their quality. Returns
    ``(estimator, history, labels folder, quality)``."""
    import dataclasses
    import shutil

    from stepreg.dape import EdgeEstimator

    engine.state.seed_everything(seed)
    estimator = EdgeEstimator(inputs)
    module = FrozenPredictions(model, estimator, train_iters)
    estimator.train()  # its BatchNorms train; the stereo model stays in eval mode
    config = dataclasses.replace(engine.build_objective("ros_dcb", model_name).config, low_res=False)
    history = train_estimator(module, estimator_train_set(crop, estimator_scenes, seed), config=config,
                              steps=estimator_steps, seed=seed, train_iters=train_iters, weight_decay=weight_decay,
                              extra_steps=extra_steps, label=label)
    estimator.eval()
    target = target_scenes(tuple(crop), target_count, seed)
    shutil.rmtree(work / "target", ignore_errors=True)
    labels = engine.pseudo_labels.label_dataset(model, estimator, target, work / "target", iters=train_iters)
    return estimator, history, labels, label_quality(labels, target, ESTIMATOR["label_t"])
