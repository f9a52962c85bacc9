"""What one cell does, over :mod:`stepreg.engine` (``fit`` is the one training loop,
``evaluate`` / ``label_dataset`` / ``label_quality`` the evaluation and pseudo labels).

* :func:`run_train_cell`: train on the source domain, evaluate on the four sets, probe how
  often ROS clips, save the checkpoint (DAPE starts from the ros_dcb ones);
* :func:`run_estimator_cell`: DAPE's edge estimator trained by ``fit`` on a frozen model's
  predictions (:class:`FrozenPredictions`: the model's test-mode prediction of each scene,
  computed once and looked up), its pseudo labels scored on held-out source scenes (the
  class weight is chosen there) and on the target scenes;
* :func:`run_arm_cell`: fine-tuning on sparse target ground truth, with or without the
  edge-aware loss, from the seed's ros_dcb checkpoint.

Artefacts (checkpoints, label folders) live under the work folder (``runs/``, not
committed); a cell that needs a missing one regenerates it deterministically
(:func:`ensure_artefacts`) and records whether it matches the original's digest.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from stepreg import StepwiseOutput, engine
from stepreg.dape import EdgeEstimator, edge_estimator_bce_loss, edge_target, scale_image
from stepreg.data import motorcycle, write_image
from stepreg.engine.evaluate import EvalResult

from .grid import EVAL_SETS, Cell, Settings, dape_cell, fmt_m, pretrained_cell, share_cells

# Scene seeds of the DAPE data (build_dataset adds its own offsets; distinct from every training seed).
ESTIMATOR_SEED = 1000     # source scenes the estimator trains on (never seen by the stereo model)
SELECT_SEED = 2000        # held-out source scenes on which the estimator's share is chosen
TARGET_SEED = 3000        # target scenes that are labelled, sparsified and fine-tuned on
F1_THRESHOLDS = tuple(k / 20 for k in range(1, 20))


# --------------------------------------------------------------------------- data
@functools.lru_cache(maxsize=None)
def eval_sets(s: Settings) -> Dict[str, List[Dict[str, Any]]]:
    """The fixed evaluation sets (the same for every cell): 32 held-out scenes of each
    synthetic set (split "val", seed 0) and the Motorcycle pair."""
    sets = {}
    for key, name in EVAL_SETS.items():
        ds = engine.build_dataset(name, split="val", size=s.crop, num_samples=s.eval_samples, seed=0)
        sets[key] = [ds[i] for i in range(len(ds))]
    if s.motorcycle:
        sets["motorcycle"] = [motorcycle()]
    return sets


def metrics_of(res: EvalResult) -> Dict[str, Any]:
    return {"num_samples": res.num_samples, "seconds_per_sample": res.seconds, **res.metrics}


def evaluate_all(model: torch.nn.Module, s: Settings) -> Dict[str, Dict[str, Any]]:
    """Metrics on every evaluation set; real pairs by the real-pair protocol (at the
    training scene width, metrics at native resolution)."""
    out = {}
    for key, data in eval_sets(s).items():
        width = s.real_width if key == "motorcycle" else None
        out[key] = metrics_of(engine.evaluate(model, data, iters=s.valid_iters, width=width))
    return out


def source_train_set(s: Settings, seed: int, scene_seed: Optional[int] = None) -> engine.TrainingSet:
    """Fresh source scenes (``train_samples`` of them: a run never repeats one), no augmentation."""
    base = engine.build_dataset("synthetic", size=s.crop, num_samples=s.train_samples,
                                seed=seed if scene_seed is None else scene_seed)
    return engine.TrainingSet(base, augmentor=None, seed=seed)


@functools.lru_cache(maxsize=4)
def target_scenes(s: Settings, seed: int) -> List[Dict[str, Any]]:
    """The target scenes DAPE labels, sparsifies and fine-tunes on (rendered once, kept in memory)."""
    ds = engine.build_dataset("synthetic_target", size=s.crop, num_samples=s.dape_target_samples,
                              seed=TARGET_SEED + seed)
    return [ds[i] for i in range(len(ds))]


@functools.lru_cache(maxsize=2)
def selection_scenes(s: Settings, seed: int) -> List[Dict[str, Any]]:
    """Held-out source scenes on which the estimator's share is chosen (kept in memory)."""
    ds = engine.build_dataset("synthetic", split="val", size=s.crop, num_samples=s.estimator_select,
                              seed=SELECT_SEED + seed)
    return [ds[i] for i in range(len(ds))]


def _batch(items: Sequence[Dict[str, Any]], n: int) -> Dict[str, torch.Tensor]:
    items = list(items)[:n]
    return {k: torch.stack([it[k] for it in items]) for k in ("left", "right", "disp", "valid")}


# --------------------------------------------------------------------------- the fit wrapper
def curve_steps(steps: int, points: int) -> List[int]:
    """Step 0 and ``points`` evenly spaced steps ending at ``steps``."""
    return sorted({0} | {max(1, round(steps * k / points)) for k in range(1, points + 1)})


def train(module: torch.nn.Module, dataset, *, s: Settings, config, steps: int, lr: float, seed: int,
          batch_size: Optional[int] = None, params: Optional[Sequence[torch.nn.Parameter]] = None,
          curve: Optional[Callable[[], Dict[str, float]]] = None, curve_points: int = 0,
          log_every: int = 25, label: str = "", **options: Any) -> Dict[str, Any]:
    """``steps`` steps of :func:`stepreg.engine.fit` with the recipe's optimizer
    (:func:`stepreg.engine.build_optimizer`, ``extra_steps`` and ``weight_decay`` of the
    settings); ``options``: more fields of the :class:`~stepreg.engine.TrainConfig`.
    ``curve()`` is evaluated at :func:`curve_steps` (its time is not step time).
    Returns the training-loss windows, the curve, and the step cost: mean and median wall
    seconds per step and median CPU seconds of this process per step (data loading included
    unless a DataLoader worker does it; evaluation excluded)."""
    cfg = engine.TrainConfig(config, steps, batch_size or s.batch_size, s.train_iters, lr=lr,
                             weight_decay=s.weight_decay, extra_steps=s.extra_steps, seed=seed,
                             num_workers=s.num_workers, **options)
    log = engine.LossLog(log_every)
    marks = set(curve_steps(steps, curve_points)) if curve is not None and curve_points else set()
    points: List[Dict[str, Any]] = []
    durations: List[float] = []
    cpu: List[float] = []
    clock = {"last": 0.0, "cpu": 0.0, "skipped": 0}
    t_start = time.perf_counter()

    def point(step: int) -> None:
        points.append({"step": step, **curve()})

    def after_step(step: int, res: engine.StepResult) -> None:
        now = time.perf_counter()
        durations.append(now - clock["last"])
        cpu.append(time.process_time() - clock["cpu"])
        clock["skipped"] += int(res.skipped)
        log(step, res)
        if step == steps:
            log.flush(step)
        if step in marks:
            point(step)
        if step % max(1, steps // 10) == 0 or step == steps:
            rate = float(np.mean(durations))
            loss = log.last["total"] if log.last else res.parts["total"]
            extra = f" | in-domain EPE {points[-1]['epe']:.3f}" if points and points[-1]["step"] == step else ""
            print(f"  [{label}] step {step:>5d}/{steps} | loss {loss:.3f} | {rate:.3f} s/step{extra}", flush=True)
        clock["last"], clock["cpu"] = time.perf_counter(), time.process_time()

    if 0 in marks:
        point(0)
    before = time.perf_counter() - t_start
    clock["last"], clock["cpu"] = time.perf_counter(), time.process_time()
    done = engine.fit(module, dataset, cfg, params=params, hooks=[after_step])
    rows = [{k: v for k, v in row.items() if k != "skipped"} for row in log.rows]
    return {"train_loss": rows, "curve": points, "steps": done.step, "seconds": before + done.seconds,
            "seconds_curve": before + done.seconds_in_hooks,
            "seconds_per_step": done.seconds_training / max(done.step, 1),
            "median_seconds_per_step": _median_after_warmup(durations),
            "median_cpu_seconds_per_step": _median_after_warmup(cpu),
            "skipped_steps": clock["skipped"]}


def _median_after_warmup(values: Sequence[float], warmup: int = 5) -> Optional[float]:
    return float(np.median(values[min(warmup, len(values) - 1):])) if len(values) else None


def convergence(curve: Sequence[Dict[str, Any]], final_epe: float, *, limit: float = 1.0,
                tail: float = 0.3, improvement: float = 0.05) -> Dict[str, Any]:
    """The issue's rule: in-domain held-out EPE <= ``limit`` px and the learning curve improving
    by less than ``improvement`` (relative) over the last ``tail`` of its steps (from the curve
    point nearest ``(1 - tail) * steps`` to the end)."""
    pts = [p for p in curve if p["step"] > 0]
    if not pts:
        return {"epe_ok": final_epe <= limit, "flat": None, "learned": False}
    end = pts[-1]
    at = min(pts, key=lambda p: abs(p["step"] - (1 - tail) * end["step"]))
    rel = (at["epe"] - end["epe"]) / at["epe"] if at["epe"] > 0 else 0.0
    epe_ok, flat = final_epe <= limit, rel < improvement
    return {"limit_px": limit, "final_epe": final_epe, "epe_ok": bool(epe_ok), "from_step": at["step"],
            "from_epe": at["epe"], "last_tail_improvement": rel, "flat": bool(flat), "learned": bool(epe_ok and flat)}


def in_domain_curve(model: torch.nn.Module, s: Settings, *, also: Sequence[str] = ()) -> Callable[[], Dict[str, float]]:
    """A learning-curve point: EPE and ratio on the in-domain evaluation scenes (and on ``also``)."""
    sets = eval_sets(s)

    def curve() -> Dict[str, float]:
        res = engine.evaluate(model, sets["source"], iters=s.valid_iters)
        out = {"epe": res.metrics["px/epe"], "ratio": res.metrics["ratio"]}
        for key in also:
            r = engine.evaluate(model, sets[key], iters=s.valid_iters)
            out[f"{key}_epe"], out[f"{key}_ratio"] = r.metrics["px/epe"], r.metrics["ratio"]
        return out

    return curve


# --------------------------------------------------------------------------- ROS clipping
@torch.no_grad()
def clip_fractions(model: torch.nn.Module, batch: Dict[str, torch.Tensor], *, span: float, iters: int,
                   max_disp: float) -> List[float]:
    """Per update k, the fraction of valid pixels whose full-resolution ROS target is
    clipped, ``|gt - prev_k| > span`` (``span = full_span * m``; prev_1 = 0 for RAFT-Stereo,
    else the init; prev_k = the (k-1)-th prediction), in the training forward of ``model``
    (BatchNorm frozen) on ``batch``."""
    module = engine.TrainingModule(model)
    with engine.eval_mode(model, train=True):
        engine.freeze_bn(model)
        out, _ = module(batch["left"], batch["right"], iters=iters)
    gt = batch["disp"].float()
    mask = batch["valid"].bool() & torch.isfinite(gt) & (gt.abs() < max_disp)
    prev = out.init.float() if out.init is not None else torch.zeros_like(gt)
    n = mask.sum().clamp_min(1)
    fractions = []
    for p in out.preds:
        fractions.append(float((((gt - prev).abs() > span) & mask).sum() / n))
        prev = p.float()
    return fractions


# --------------------------------------------------------------------------- artefacts
def cell_dir(work: Path, s: Settings, cell: Cell) -> Path:
    return work / s.name / cell.id


def checkpoint_path(work: Path, s: Settings, cell: Cell) -> Path:
    return cell_dir(work, s, cell) / "model.pt"


def _config(model_config) -> Dict[str, Any]:
    return dataclasses.asdict(model_config)


# --------------------------------------------------------------------------- training cells
def run_train_cell(cell: Cell, s: Settings, work: Path) -> Dict[str, Any]:
    """Experiments 1 and 2: train on the source domain, evaluate on every set."""
    engine.seed_everything(cell.seed)
    model, objective = engine.prepare_model(cell.model, s.preset, cell.objective, cell.m)
    module = engine.TrainingModule(model, config=objective.config)
    module.train()
    engine.freeze_bn(module)
    history = train(module, source_train_set(s, cell.seed), s=s, config=objective.config, steps=s.steps, lr=s.lr,
                    seed=cell.seed, curve=in_domain_curve(model, s), curve_points=s.curve_points, label=cell.id)
    path = engine.save_checkpoint(checkpoint_path(work, s, cell), model=model.state_dict(), step=s.steps,
                                  config={"model": cell.model, "config": s.preset, "objective": cell.objective,
                                          "m": objective.m})
    t_eval = time.perf_counter()
    metrics = evaluate_all(model, s)
    probe = _batch(eval_sets(s)["source"], s.clip_batch)
    span = objective.config.full_span * objective.m
    fractions = clip_fractions(model, probe, span=span, iters=s.train_iters, max_disp=objective.config.max_disp)
    return {
        "objective_config": _config(objective.config), "sru": objective.sru, "m": objective.m, "steps": s.steps,
        "parameters": sum(p.numel() for p in model.parameters()), "history": history, "metrics": metrics,
        "convergence": convergence(history["curve"], metrics["source"]["px/epe"]),
        "clip_fraction": {"per_update": fractions, "span_px": span,
                          "probe": f"first {probe['disp'].shape[0]} in-domain evaluation scenes, training forward "
                                   f"({s.train_iters} updates) of the trained model",
                          "note": "baseline: what ROS with this m would clip (its targets are never clipped)"
                          if cell.objective == "baseline" else ""},
        "digest": engine.parameter_digest(model), "checkpoint": str(path),
        "seconds_train": history["seconds"], "seconds_eval": time.perf_counter() - t_eval,
    }


def load_pretrained(s: Settings, seed: int, work: Path):
    """The seed's ros_dcb m = 5 model (weights from its cell's checkpoint) and objective."""
    pre = pretrained_cell(s, seed)
    model, objective = engine.prepare_model(pre.model, s.preset, pre.objective, pre.m)
    ckpt = engine.load_training_checkpoint(checkpoint_path(work, s, pre))
    model.load_state_dict(ckpt["model"])
    return model, objective


# --------------------------------------------------------------------------- DAPE: the estimator
def estimator_loss(share: Optional[float]):
    """``"authors"`` (:func:`stepreg.dape.edge_estimator_loss`, the reference; ``share`` None) or the
    class-weighted :func:`stepreg.dape.edge_estimator_bce_loss` with ``positive_share=share``."""
    if share is None:
        return "authors"
    return functools.partial(edge_estimator_bce_loss, positive_share=share)


def pr_curve(labels: Path, dataset, thresholds: Sequence[float] = F1_THRESHOLDS) -> List[Dict[str, float]]:
    """Precision / recall / F1 of the labels (edge >= t) against the ground truth's edges
    (:func:`stepreg.engine.label_quality`) at every threshold."""
    rows = []
    for t in thresholds:
        q = engine.label_quality(labels, dataset, t=t)
        p, r = q["precision"], q["recall"]
        rows.append({"t": t, "precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r > 0 else 0.0})
    return rows


def _quality(labels: Path, dataset, t: float) -> Dict[str, Any]:
    q = engine.label_quality(labels, dataset, t=t)
    p, r = q["precision"], q["recall"]
    curve = pr_curve(labels, dataset)
    best = max(curve, key=lambda row: row["f1"])
    return {"t": t, "precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r > 0 else 0.0,
            "best_f1": best, "curve": curve}


class FrozenPredictions(torch.nn.Module):
    """A training module for :func:`stepreg.engine.fit` that trains only DAPE's edge estimator
    on a frozen stereo model: ``forward(left, right, iters)`` returns the model's test-mode
    prediction (:func:`stepreg.engine.predict` at ``iters`` updates: what
    :func:`stepreg.engine.label_dataset` feeds the estimator later) as a one-prediction
    :class:`~stepreg.StepwiseOutput` (no graph) and the estimator's edge map of it. A
    prediction is a pure function of the pair, so it is computed once per scene and looked
    up by the left image's bytes afterwards (the estimator trains for many epochs of a fixed
    scene set, as the probe)."""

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
            with engine.eval_mode(self.model):
                pred = engine.predict(self.model, left[missing], right[missing], iters=self.iters)
            for i, p in zip(missing, pred):
                self._memo[keys[i]] = p
            self.computed += len(missing)
        disp = torch.stack([self._memo[k] for k in keys])
        edge = self.estimator(disp, scale_image(left))
        return StepwiseOutput(init=None, preds=[disp], prevs=None, deltas=None, factor=1), edge


def estimator_train_set(s: Settings, seed: int) -> engine.TrainingSet:
    """The fixed source scenes the estimator trains on (never seen by the stereo model; rendered
    once and kept in memory, as their predictions are)."""
    ds = engine.build_dataset("synthetic", size=s.crop, num_samples=s.estimator_scenes, seed=ESTIMATOR_SEED + seed)
    return engine.TrainingSet([ds[i] for i in range(len(ds))], augmentor=None, seed=seed)


def run_estimator_cell(cell: Cell, s: Settings, work: Path, share: Optional[float] = None) -> Dict[str, Any]:
    """Pre-train DAPE's edge estimator on the seed's frozen ros_dcb model (source scenes it
    never saw; ``share`` None: the authors' loss, else the class-weighted one), then label
    held-out source scenes (where the share is chosen) and the target scenes (the
    fine-tuning data) with :func:`stepreg.engine.label_dataset`."""
    out = cell_dir(work, s, cell)
    model, objective = load_pretrained(s, cell.seed, work)
    model.eval()
    engine.seed_everything(cell.seed)
    estimator = EdgeEstimator()
    module = FrozenPredictions(model, estimator, s.train_iters)
    estimator.train()  # its BatchNorms train (as the probe); the stereo model stays in eval mode
    config = dataclasses.replace(objective.config, low_res=False)  # the disparity loss is a constant here
    history = train(module, estimator_train_set(s, cell.seed), s=s, config=config, steps=s.estimator_steps,
                    lr=s.estimator_lr, seed=cell.seed, batch_size=s.estimator_batch,
                    params=list(estimator.parameters()), estimator_loss=estimator_loss(share), use_edges=False,
                    log_every=50, label=cell.id)
    history["predictions_computed"] = module.computed
    estimator.eval()
    t_label = time.perf_counter()
    select = selection_scenes(s, cell.seed)
    src = engine.label_dataset(model, estimator, select, out / "source", iters=s.train_iters)
    target = target_scenes(s, cell.seed)
    tgt = engine.label_dataset(model, estimator, target, out / "target", iters=s.train_iters)
    engine.save_checkpoint(out / "estimator.pt", model=estimator.state_dict(), step=s.estimator_steps)
    return {"steps": s.estimator_steps, "loss": "authors" if share is None else "bce",
            "positive_share": share, "estimator_iters": s.train_iters, "history": history,
            "source_quality": _quality(src, select, s.label_t), "target_quality": _quality(tgt, target, s.label_t),
            "labels": str(tgt), "digest": engine.parameter_digest(estimator),
            "seconds_train": history["seconds"], "seconds_eval": time.perf_counter() - t_label}


def chosen_share(s: Settings, res: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    """The ``positive_share`` whose labels have the best F1 at ``label_t`` on held-out *source*
    scenes, among the candidates trained on ``share_seed`` (target numbers play no part)."""
    cells = share_cells(s)
    missing = [c.id for c in cells if c.id not in res]
    if missing:
        raise RuntimeError(f"the share is chosen from cells not done yet: {missing}")
    f1 = {fmt_m(c.share): res[c.id]["source_quality"]["f1"] for c in cells}
    best = max(cells, key=lambda c: (res[c.id]["source_quality"]["f1"], -cells.index(c)))
    return {"by": f"F1 of the labels (edge >= {s.label_t:g}) on {s.estimator_select} held-out source scenes, "
                  f"seed {s.share_seed}'s estimators", "f1": f1, "share": best.share, "cell": best.id}


def bce_cell(s: Settings, seed: int, res: Dict[str, Dict[str, Any]]) -> Cell:
    """The seed's class-weighted estimator with the chosen share."""
    if seed == s.share_seed:
        return dape_cell(s, f"est-bce{fmt_m(chosen_share(s, res)['share'])}", seed)
    return dape_cell(s, "est-bce", seed)


def label_choice(s: Settings, seed: int, res: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    """Which estimator's labels the pseudo-label arms use: the authors' if its target labels meet
    the bar (precision and recall >= ``label_bar`` at ``label_t``), else the class-weighted one
    with the chosen share (also when neither meets it: then ``meets_bar`` is False)."""
    authors, bce = dape_cell(s, "est-authors", seed), bce_cell(s, seed, res)
    missing = [c.id for c in (authors, bce) if c.id not in res]
    if missing:
        raise RuntimeError(f"seed {seed}: estimator cells not done: {missing}")
    bar_p, bar_r = s.label_bar

    def meets(c: Cell) -> bool:
        q = res[c.id]["target_quality"]
        return q["precision"] >= bar_p and q["recall"] >= bar_r

    chosen = authors if meets(authors) else bce
    return {"share": chosen_share(s, res), "authors_meets_bar": meets(authors), "bce_meets_bar": meets(bce),
            "bce_cell": bce.id, "chosen": chosen.id, "meets_bar": meets(chosen)}


def labels_dir(work: Path, s: Settings, estimator_cell: Cell) -> Path:
    """Where an estimator cell's target pseudo labels are (:func:`stepreg.engine.label_dataset`'s layout)."""
    return cell_dir(work, s, estimator_cell) / "target" / "pseudo_labels"


# --------------------------------------------------------------------------- DAPE: the arms
def write_oracle_labels(dataset, out: Path) -> Path:
    """``out/<name>.png``: the soft ground-truth edge map of every scene
    (:func:`stepreg.dape.edge_target`, the estimator's training target), 8-bit like the pseudo
    labels: what a perfect estimator would write. Written once, atomically (temp dir + rename)."""
    if out.is_dir():
        return out
    tmp = out.parent / f".{out.name}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    for i in range(len(dataset)):
        sample = dataset[i]
        edge = edge_target(sample["disp"][None])[0, 0]
        path = tmp / f"{sample['name']}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, np.round(edge.clamp(0, 1).numpy() * 255).astype(np.uint8))
    os.replace(tmp, out)
    return out


def oracle_labels_dir(work: Path, s: Settings, seed: int) -> Path:
    return work / s.name / f"oracle_labels__seed{seed}"


def run_arm_cell(cell: Cell, s: Settings, work: Path, labels: Path, extra: Dict[str, Any]) -> Dict[str, Any]:
    """Fine-tune the seed's ros_dcb model on its sparsified target scenes (``labels``: the edge
    maps that define the sparsification and, for ``edge-t*`` / ``oracle-t*``, the edge-aware
    term's pseudo labels). Every arm of a label family sees the same mask, data order and
    starting weights."""
    model, objective = load_pretrained(s, cell.seed, work)
    start = engine.parameter_digest(model)
    target = engine.TrainingSet(target_scenes(s, cell.seed), augmentor=None, seed=cell.seed, edge_root=labels,
                                sparsify="fixed", sparsify_t=s.sparsify_t, sparsify_keep=s.sparsify_keep)
    density = float(np.mean([float(target[(0, i)]["valid"].float().mean()) for i in range(len(target))]))
    config = dataclasses.replace(objective.config, low_res=False)  # as the authors when fine-tuning
    module = engine.TrainingModule(model)
    module.train()
    engine.freeze_bn(module)
    t = cell.edge_t
    history = train(module, target, s=s, config=config, steps=s.finetune_steps, lr=s.finetune_lr, seed=cell.seed,
                    curve=in_domain_curve(model, s, also=("target",)), curve_points=s.finetune_curve_points,
                    use_edges=t is not None, edge_t=0.25 if t is None else t, edge_weight=s.dape_edge_weight,
                    label=cell.id)
    t_eval = time.perf_counter()
    metrics = evaluate_all(model, s)
    return {**extra, "steps": s.finetune_steps, "objective_config": _config(config), "edge_t": t,
            "edge_loss": t is not None, "labels": "oracle" if cell.oracle else "pseudo", "labels_dir": str(labels),
            "sparse_density": density, "start_digest": start, "history": history, "metrics": metrics,
            "seconds_train": history["seconds"], "seconds_eval": time.perf_counter() - t_eval}


# --------------------------------------------------------------------------- dispatch
def _regenerate(cell: Cell, s: Settings, results: Path, work: Path, produced: Path, make: Callable[[], Dict[str, Any]],
                res: Dict[str, Dict[str, Any]]) -> Optional[Dict[str, Any]]:
    """Rebuild a missing artefact (``produced``) of a finished cell by running its body again
    (deterministic) under a lock; returns a note comparing the digests, None when nothing was missing."""
    from .scheduler import held

    if produced.exists():
        return None
    with held(results, cell.id + ".artefacts"):
        if produced.exists():
            return None
        print(f"  regenerating the artefacts of {cell.id} (missing {produced})", flush=True)
        again = make()
    want = res.get(cell.id, {}).get("digest")
    return {"cell": cell.id, "digest": again["digest"], "matches": again["digest"] == want}


def run(cell: Cell, s: Settings, results: Path, work: Path) -> Dict[str, Any]:
    """The body of any cell (what :func:`benchmarks.experiments.scheduler.run_cell` records)."""
    from .scheduler import load_results

    if cell.kind == "train":
        return run_train_cell(cell, s, work)
    res = load_results(results)
    pre = pretrained_cell(s, cell.seed)
    notes = [_regenerate(pre, s, results, work, checkpoint_path(work, s, pre), lambda: run_train_cell(pre, s, work),
                         res)]
    extra: Dict[str, Any] = {"pretrained_cell": pre.id, "pretrained_digest": res.get(pre.id, {}).get("digest")}
    if cell.estimator is not None:
        share = None if cell.estimator == "authors" else (cell.share if cell.share is not None
                                                          else chosen_share(s, res)["share"])
        body = run_estimator_cell(cell, s, work, share)
        if cell.estimator == "bce" and cell.share is None:
            body["share_choice"] = chosen_share(s, res)
    else:
        if cell.oracle:
            from .scheduler import held

            with held(results, f"oracle_labels__seed{cell.seed}"):
                labels = write_oracle_labels(target_scenes(s, cell.seed), oracle_labels_dir(work, s, cell.seed))
        else:
            choice = label_choice(s, cell.seed, res)
            est = Cell.parse(choice["chosen"])
            share = None if est.estimator == "authors" else choice["share"]["share"]
            labels = labels_dir(work, s, est)
            notes.append(_regenerate(est, s, results, work, labels, lambda: run_estimator_cell(est, s, work, share),
                                     res))
            extra["label_choice"] = choice
        body = run_arm_cell(cell, s, work, labels, extra)
    body.update(extra)
    body["regenerated"] = [n for n in notes if n is not None]
    return body
