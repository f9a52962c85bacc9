"""Small, reproducible replication of SR-Stereo's and DAPE's claims on a CPU (issue 6).

    python benchmarks/experiments.py --quick            # reduced grid, <= 10 min, results/quick/
    python benchmarks/experiments.py                    # the full grid (resumable by cell)
    python benchmarks/experiments.py --list             # the grid, done / pending
    python benchmarks/experiments.py --only dape --seeds 0
    python benchmarks/experiments.py --report           # regenerate EXPERIMENTS.md only

Experiments (every hyperparameter is fixed below, in :data:`FULL`, the same
for every objective, chosen before any cross-domain number was seen):

1. ``generalisation``: tiny RAFT-Stereo and tiny IGEV-Stereo trained on the
   synthetic source domain with objectives baseline / ros / ros_dcb / sru
   (``stepreg.training.OBJECTIVES``), evaluated on held-out source scenes,
   held-out target-domain scenes and the Motorcycle pair; plus, per cell, the
   fraction of valid pixels whose full-resolution ROS target was clipped at
   each update (``|gt - prev| > 6 m``) on a fixed held-out source batch.
2. ``clip_range``: ros_dcb on the tiny RAFT-Stereo with m in {1, 2, 3, 5}
   (m = 5 is experiment 1's ros_dcb cell: same run, not trained twice).
3. ``dape``: pre-train the tiny RAFT-Stereo + DAPE's edge estimator on the
   source domain, write edge pseudo labels for target scenes, sparsify their
   ground truth (pseudo-label edge pixels dropped, half the rest kept, one mask
   per scene, the same for every arm), fine-tune without and with the
   edge-aware loss (background threshold t in {0.25, 0.5, 1.0}), evaluate on
   dense held-out target ground truth: all / edge / flat pixels.

A *cell* is one training run: ``train__<model>__<objective>__m<m>__seed<s>``
(experiments 1 and 2) or ``dape__<model>__<objective>__<arm>__seed<s>``; its
result is ``benchmarks/results/<cell>.json``. A cell whose JSON exists is
skipped, so the grid can be completed over several sessions. Several runners
may work on one folder at once (``--jobs N`` starts N workers; the default is one
per CPU this process may use): a cell is
claimed with a lock file (``.locks/<cell>.lock``, holding the pid). DAPE's
fine-tuning cells need their seed's pre-trained model and pseudo labels
(``runs/experiments/<grid>/``, not committed); where those are missing (a
fresh clone) they are regenerated, deterministically, by the cell that needs
them. After every cell EXPERIMENTS.md is regenerated from all JSONs present.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import functools
import importlib.util
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import torch

from stepreg import engine
from stepreg.adapters import model_spec
from stepreg.dape import EdgeEstimator, edge_target
from stepreg.data import motorcycle, write_image

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
QUICK_RESULTS = RESULTS / "quick"
REPORT = ROOT / "EXPERIMENTS.md"
WORK = ROOT / "runs" / "experiments"
EXPERIMENTS = ("generalisation", "clip_range", "dape")
MODEL_NAMES = {"raft_stereo": "RAFT-Stereo (tiny)", "igev_stereo": "IGEV-Stereo (tiny)"}


# --------------------------------------------------------------------------- settings (fixed in code)
@dataclass(frozen=True)
class Settings:
    """Every hyperparameter of a grid. Identical for every objective."""

    name: str
    crop: Tuple[int, int] = (64, 128)        # training and synthetic evaluation size (H, W)
    train_samples: int = 1000                # synthetic source scenes (seeded by the cell's seed)
    batch_size: int = 2
    steps_raft: int = 1000
    steps_igev: int = 1000
    lr: float = 4e-4                         # OneCycleLR peak (AdamW, upstream recipe)
    weight_decay: float = 1e-5
    train_iters: int = 8                     # updates per training forward
    valid_iters: int = 16                    # updates at evaluation
    source_eval: int = 64                    # held-out source scenes (fixed, the same for every cell)
    target_eval: int = 64                    # held-out target scenes (fixed)
    motorcycle: bool = True                  # the skimage Motorcycle pair (741x500, as shipped)
    curve_every: int = 100                   # learning-curve point: val EPE on held-out source scenes
    curve_samples: int = 8
    log_every: int = 25                      # training-loss window
    clip_batch: int = 8                      # held-out source scenes of the clip-fraction probe
    models: Tuple[str, ...] = ("raft_stereo", "igev_stereo")
    objectives: Tuple[str, ...] = ("baseline", "ros", "ros_dcb", "sru")
    seeds: Tuple[int, ...] = (0, 1, 2)
    clip_ms: Tuple[float, ...] = (1.0, 2.0, 3.0, 5.0)
    clip_seeds: Tuple[int, ...] = (0, 1)
    dape_model: str = "raft_stereo"
    dape_objective: str = "ros_dcb"
    dape_pretrain_steps: int = 1000
    dape_finetune_steps: int = 250
    dape_finetune_lr: float = 1e-4
    dape_target_samples: int = 64            # target scenes labelled and fine-tuned on (seeded)
    dape_ts: Tuple[float, ...] = (0.25, 0.5, 1.0)
    dape_edge_weight: float = 1.0
    dape_sparsify_t: float = 0.25            # sparsification: pseudo-label edges >= t dropped
    dape_sparsify_keep: float = 0.5          # ... and each remaining pixel kept with p = 0.5
    dape_seeds: Tuple[int, ...] = (0, 1, 2)
    # Post-hoc diagnostic, added after the estimator was seen to barely fire (before any oracle number
    # existed): arms whose pseudo labels are the ground truth's own edge map (see run_dape_cell).
    dape_oracle: bool = True
    experiments: Tuple[str, ...] = EXPERIMENTS

    def steps(self, model: str) -> int:
        return {"raft_stereo": self.steps_raft, "igev_stereo": self.steps_igev}[model]


FULL = Settings(name="full")
QUICK = Settings(
    name="quick", steps_raft=200, steps_igev=200, source_eval=16, target_eval=16, curve_every=50,
    curve_samples=4, models=("raft_stereo",), objectives=("baseline", "ros_dcb"), seeds=(0,),
    dape_pretrain_steps=200, dape_finetune_steps=60, dape_target_samples=32, dape_ts=(0.25,), dape_seeds=(0,),
    dape_oracle=False, experiments=("generalisation", "dape"),
)

# Why these numbers (measured before any cross-domain result existed; see EXPERIMENTS.md).
CHOICE_NOTE = (
    "the per-step cost was measured first (`--timing`, table below; one thread, batch 2, 64x128, 8 updates, "
    "data included, while other jobs shared the 2 cores): 0.37-0.52 s for the tiny RAFT-Stereo (baseline / "
    "ros_dcb / sru) and 0.47-0.73 s for the tiny IGEV-Stereo. At that cost 1,500 steps for the 30 training "
    "cells alone would take ~5.6 CPU-hours, so every training cell gets 1,000 steps at batch 2 (2,000 scenes "
    "seen, 2 epochs of the 1,000 source scenes) and DAPE 1,000 pre-training + 250 fine-tuning steps: about "
    "5 CPU-hours for the whole grid by the same measurement, somewhat above the 4-hour aim and at the low end "
    "of the 1,500-3,000 steps the issue suggests. OneCycleLR anneals the rate linearly to 0, so the curves "
    "flatten by construction at the end; the learning-curve plots show whether they had stopped improving "
    "before that. lr 4e-4 (fine-tuning 1e-4) and 8 / 16 updates are the repository's tiny-model demo values "
    "(`make demo`, examples/dape.py). All of this was fixed before any cross-domain number existed; nothing "
    "was tuned on the target domain or the Motorcycle pair."
)


def _fmt_m(m: float) -> str:
    return f"{m:g}"


# --------------------------------------------------------------------------- cells
@dataclass(frozen=True)
class Cell:
    kind: str            # "train" | "dape"
    model: str
    objective: str
    setting: str         # "m5" ... | "pretrained", "sparse", "edge-t0.25" ...
    seed: int

    @property
    def id(self) -> str:
        return f"{self.kind}__{self.model}__{self.objective}__{self.setting}__seed{self.seed}"

    @property
    def m(self) -> float:
        return float(self.setting[1:]) if self.kind == "train" else model_spec(self.model).default_m

    @property
    def edge_t(self) -> Optional[float]:
        """The edge-aware loss's t of a DAPE arm (``edge-t<t>``, ``oracle-t<t>``); None without the loss."""
        return float(self.setting.split("-t", 1)[1]) if self.setting.startswith(("edge-t", "oracle-t")) else None

    @property
    def oracle(self) -> bool:
        """A DAPE arm whose pseudo labels are the ground truth's edge map (``oracle-*``)."""
        return self.setting.startswith("oracle")

    @classmethod
    def parse(cls, cell_id: str) -> "Cell":
        parts = cell_id.split("__")
        if len(parts) != 5 or parts[0] not in ("train", "dape") or not parts[4].startswith("seed"):
            raise ValueError(f"not a cell id: {cell_id!r}")
        return cls(parts[0], parts[1], parts[2], parts[3], int(parts[4][4:]))


def _train_cell(model: str, objective: str, seed: int, m: Optional[float] = None) -> Cell:
    return Cell("train", model, objective, "m" + _fmt_m(model_spec(model).default_m if m is None else m), seed)


def dape_arms(s: Settings) -> List[str]:
    oracle = ["oracle-sparse", f"oracle-t{_fmt_m(s.dape_ts[0])}"] if s.dape_oracle else []
    return ["pretrained", "sparse"] + [f"edge-t{_fmt_m(t)}" for t in s.dape_ts] + oracle


def dape_comparisons(s: Settings) -> List[Tuple[str, str, str]]:
    """``(arm, reference arm, description)`` of every edge-aware DAPE arm: each ``edge-t*`` vs
    ``sparse``, the oracle arm vs ``oracle-sparse``."""
    out = [(f"edge-t{_fmt_m(t)}", "sparse", f"t = {t:g} − without") for t in s.dape_ts]
    if s.dape_oracle:
        t0 = _fmt_m(s.dape_ts[0])
        out.append((f"oracle-t{t0}", "oracle-sparse", f"oracle edges, t = {t0} − without (post hoc)"))
    return out


def _train_cells(model: str, objective: str, seeds: Sequence[int], m: Optional[float] = None) -> List[Cell]:
    return [_train_cell(model, objective, sd, m) for sd in seeds]


def _dape_cells(s: Settings, arm: str) -> List[Cell]:
    return [Cell("dape", s.dape_model, s.dape_objective, arm, sd) for sd in s.dape_seeds]


def grid(s: Settings, only: Optional[Sequence[str]] = None, seeds: Optional[Sequence[int]] = None) -> List[Cell]:
    """Every cell, in the order they are run: the tiny RAFT-Stereo's generalisation cells of the
    first two seeds (one seed per objective, then the next: a spread as early as possible), the
    clip range, the third RAFT-Stereo seed, then IGEV-Stereo and DAPE seed by seed."""
    wanted = [e for e in s.experiments if only is None or e in only]
    use = lambda sd, pool: sd in pool and (seeds is None or sd in seeds)
    gen = "generalisation" in wanted
    cells: List[Cell] = []
    raft, others = s.models[:1], s.models[1:]  # the first model's cells (tiny RAFT-Stereo) run first
    for sd in s.seeds[:2]:
        cells += [_train_cell(mo, ob, sd) for mo in raft for ob in s.objectives if gen and use(sd, s.seeds)]
    if "clip_range" in wanted:
        cells += [_train_cell("raft_stereo", "ros_dcb", sd, m) for sd in s.clip_seeds if use(sd, s.clip_seeds)
                  for m in s.clip_ms]
    for sd in s.seeds[2:]:
        cells += [_train_cell(mo, ob, sd) for mo in raft for ob in s.objectives if gen and use(sd, s.seeds)]
    for sd in sorted(set(s.seeds) | set(s.dape_seeds)):
        cells += [_train_cell(mo, ob, sd) for mo in others for ob in s.objectives if gen and use(sd, s.seeds)]
        if "dape" in wanted and use(sd, s.dape_seeds):
            cells += [Cell("dape", s.dape_model, s.dape_objective, arm, sd) for arm in dape_arms(s)]
    return list(dict.fromkeys(cells))  # first occurrence of each cell (frozen dataclass: hashable by fields)


# --------------------------------------------------------------------------- environment
def machine() -> Dict[str, Any]:
    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {"cpu": cpu, "cores": os.cpu_count(), "threads": torch.get_num_threads(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}


def command() -> str:
    """The command that started this run (the parent's, for a worker)."""
    if os.environ.get("STEPREG_EXPERIMENTS_COMMAND"):
        return os.environ["STEPREG_EXPERIMENTS_COMMAND"]
    threads = os.environ.get("OMP_NUM_THREADS")
    prefix = f"OMP_NUM_THREADS={threads} " if threads else ""
    return prefix + " ".join(["python", "benchmarks/experiments.py", *map(shlex.quote, sys.argv[1:])])


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (temp file in the same folder + rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def _write_json(path: Path, obj: Any) -> None:
    _write_text(path, json.dumps(obj, indent=1, allow_nan=False) + "\n")


# --------------------------------------------------------------------------- locks
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_path(results: Path, name: str) -> Path:
    return results / ".locks" / f"{name}.lock"


def lock_holder(results: Path, name: str) -> Optional[int]:
    """pid of the live process holding lock ``name`` (stale locks are removed)."""
    path = _lock_path(results, name)
    try:
        pid = int(path.read_text().strip() or 0)
        age = time.time() - path.stat().st_mtime
    except (OSError, ValueError):
        return None
    if not pid and age < 60:  # just created, the pid not written yet
        return -1
    if pid and pid != os.getpid() and _alive(pid):
        return pid
    if pid != os.getpid():
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    return pid


def try_lock(results: Path, name: str) -> bool:
    path = _lock_path(results, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if lock_holder(results, name) is not None:
                return False
            continue  # stale lock removed: try again
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def unlock(results: Path, name: str) -> None:
    with contextlib.suppress(OSError):
        _lock_path(results, name).unlink()


@contextlib.contextmanager
def held(results: Path, name: str, poll: float = 5.0):
    """Hold lock ``name``, waiting while another live process holds it."""
    while not try_lock(results, name):
        time.sleep(poll)
    try:
        yield
    finally:
        unlock(results, name)


# --------------------------------------------------------------------------- data
@functools.lru_cache(maxsize=None)
def eval_sets(s: Settings) -> Dict[str, Any]:
    """The fixed evaluation sets (the same for every cell and seed)."""
    sets: Dict[str, Any] = {
        "source": engine.build_dataset("synthetic", split="val", size=s.crop, num_samples=s.source_eval, seed=0),
        "target": engine.build_dataset("synthetic_target", split="val", size=s.crop, num_samples=s.target_eval, seed=0),
    }
    if s.motorcycle:
        try:
            sets["motorcycle"] = [motorcycle()]
        except ImportError:
            pass  # recorded as missing in the cell's JSON
    return sets


def _batch(dataset, n: int) -> Dict[str, torch.Tensor]:
    items = [dataset[i] for i in range(min(n, len(dataset)))]
    return {k: torch.stack([it[k] for it in items]) for k in ("left", "right", "disp", "valid")}


def _metrics(res) -> Dict[str, Any]:
    return {"num_samples": res.num_samples, "seconds_per_sample": res.seconds, **res.metrics}


# --------------------------------------------------------------------------- training
def train(module: torch.nn.Module, dataset, *, config, steps: int, batch_size: int, lr: float, iters: int,
          seed: int, weight_decay: float = 1e-5, edge_t: Optional[float] = 0.25, edge_weight: float = 1.0,
          log_every: int = 25, curve=None, curve_every: int = 0, label: str = "") -> Dict[str, Any]:
    """``steps`` optimisation steps of :func:`stepreg.engine.fit` (upstream recipe:
    AdamW + OneCycleLR). ``curve(step) -> dict`` is called at step 0, every
    ``curve_every`` steps and at the end. Returns the learning curve."""
    log = engine.LossLog(log_every)
    points: List[Dict[str, Any]] = []
    spent = [0.0]  # in curve evaluations before the loop (those inside are hook time)
    t0 = time.perf_counter()

    def point(step: int) -> None:
        points.append({"step": step, **curve(step)})

    def after_step(step: int, res: engine.StepResult) -> None:
        log(step, res)
        if step == steps:
            log.flush(step)
        if curve is not None and curve_every and (step % curve_every == 0 or step == steps):
            point(step)
        if step % max(1, steps // 10) == 0 or step == steps:
            rate = (time.perf_counter() - t0 - spent[0]) / step
            loss = log.last["total"] if log.last else res.parts["total"]
            print(f"  [{label}] step {step:>5d}/{steps} | loss {loss:.3f} | {rate:.3f} s/step"
                  + (f" | val EPE {points[-1]['epe']:.3f}" if points and points[-1]["step"] == step else ""),
                  flush=True)

    if curve is not None and curve_every:
        point(0)
    spent[0] = time.perf_counter() - t0
    done = engine.fit(module, dataset, config=config, steps=steps, batch_size=batch_size, iters=iters, lr=lr,
                      weight_decay=weight_decay, seed=seed, use_edges=edge_t is not None, edge_weight=edge_weight,
                      edge_t=0.25 if edge_t is None else edge_t, hooks=[after_step])
    total = spent[0] + done.seconds
    in_curves = spent[0] + done.seconds_in_hooks
    rows = [{k: v for k, v in row.items() if k != "skipped"} for row in log.rows]
    return {"train_loss": rows, "val": points, "seconds": total, "seconds_curve": in_curves,
            "seconds_per_step": (total - in_curves) / max(steps, 1)}


@torch.no_grad()
def clip_fractions(model: torch.nn.Module, batch: Dict[str, torch.Tensor], *, m: float, span: float, iters: int,
                   max_disp: float) -> List[float]:
    """Per update k, the fraction of valid pixels whose full-resolution ROS target
    is clipped: ``|gt - prev_k| > span * m``, prev_1 = init (IGEV-Stereo) or 0
    (RAFT-Stereo), prev_k = the (k-1)-th prediction; the training forward of
    ``model`` (BatchNorm frozen) on ``batch``."""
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
        clipped = ((gt - prev).abs() > span * m) & mask
        fractions.append(float(clipped.sum() / n))
        prev = p.float()
    return fractions


def _config_dict(config) -> Dict[str, Any]:
    return dataclasses.asdict(config)


def run_train_cell(cell: Cell, s: Settings) -> Dict[str, Any]:
    """Experiments 1 and 2: train on the source domain, evaluate everywhere."""
    engine.seed_everything(cell.seed)
    model, objective = engine.prepare_model(cell.model, "tiny", cell.objective, cell.m)
    steps = s.steps(cell.model)
    train_set = engine.TrainingSet(
        engine.build_dataset("synthetic", size=s.crop, num_samples=s.train_samples, seed=cell.seed),
        augmentor=engine.build_augmentor(s.crop, sparse=False), seed=cell.seed)
    sets = eval_sets(s)
    module = engine.TrainingModule(model, config=objective.config)
    module.train()
    engine.freeze_bn(module)

    def curve(step: int) -> Dict[str, float]:
        res = engine.evaluate(model, sets["source"], iters=s.valid_iters, max_samples=s.curve_samples)
        return {"epe": res.metrics["px/epe"], "bad3": res.metrics["px/bad3"]}

    history = train(module, train_set, config=objective.config, steps=steps, batch_size=s.batch_size, lr=s.lr,
                    iters=s.train_iters, seed=cell.seed, weight_decay=s.weight_decay, log_every=s.log_every,
                    curve=curve, curve_every=s.curve_every, label=cell.id)
    t_eval = time.perf_counter()
    metrics = {name: _metrics(engine.evaluate(model, data, iters=s.valid_iters)) for name, data in sets.items()}
    probe = _batch(sets["source"], s.clip_batch)
    fractions = clip_fractions(model, probe, m=objective.m, span=objective.config.full_span, iters=s.train_iters,
                               max_disp=objective.config.max_disp)
    return {
        "objective_config": _config_dict(objective.config), "sru": objective.sru, "m": objective.m,
        "steps": steps, "parameters": sum(p.numel() for p in model.parameters()),
        "curve": history, "metrics": metrics,
        "clip_fraction": {"per_update": fractions, "span_px": objective.m * objective.config.full_span,
                          "probe": f"first {probe['disp'].shape[0]} held-out source scenes, training forward "
                                   f"({s.train_iters} updates), the trained model",
                          "note": "baseline: what ROS with this m would clip (its targets are never clipped)"
                          if cell.objective == "baseline" else ""},
        "motorcycle": "evaluated" if "motorcycle" in sets else "skipped: scikit-image missing",
        "seconds_train": history["seconds"], "seconds_eval": time.perf_counter() - t_eval,
    }


# --------------------------------------------------------------------------- DAPE
def _dape_dir(work: Path, s: Settings, seed: int) -> Path:
    return work / s.name / f"dape__{s.dape_model}__{s.dape_objective}__seed{seed}"


def _dape_target(s: Settings, seed: int):
    return engine.build_dataset("synthetic_target", size=s.crop, num_samples=s.dape_target_samples, seed=seed)


def dape_pretrain(s: Settings, seed: int, work: Path) -> Dict[str, Any]:
    """Pre-train model + edge estimator on the source domain, write pseudo labels for
    the target scenes; checkpoint and labels under ``work``. Returns what was done."""
    out = _dape_dir(work, s, seed)
    engine.seed_everything(seed)
    model, objective = engine.prepare_model(s.dape_model, "tiny", s.dape_objective)
    estimator = EdgeEstimator()
    source = engine.TrainingSet(
        engine.build_dataset("synthetic", size=s.crop, num_samples=s.train_samples, seed=seed),
        augmentor=engine.build_augmentor(s.crop, sparse=False), seed=seed)
    module = engine.TrainingModule(model, estimator)
    module.train()
    engine.freeze_bn(module)
    history = train(module, source, config=objective.config, steps=s.dape_pretrain_steps, batch_size=s.batch_size,
                    lr=s.lr, iters=s.train_iters, seed=seed, weight_decay=s.weight_decay, log_every=s.log_every,
                    label=f"dape pre-train seed {seed}")
    model.eval(), estimator.eval()
    labels = engine.label_dataset(model, estimator, _dape_target(s, seed), out, iters=s.valid_iters)
    quality = engine.label_quality(labels, _dape_target(s, seed))
    engine.save_checkpoint(out / "pretrained.pt", model=model.state_dict(), edge_estimator=estimator.state_dict(),
                      step=s.dape_pretrain_steps,
                      config={"model": s.dape_model, "config": "tiny", "objective": s.dape_objective,
                              "m": objective.m})
    return {"curve": history, "pseudo_labels": quality, "digest": engine.parameter_digest(model), "dir": str(out)}


def write_oracle_labels(s: Settings, seed: int, out: Path) -> Path:
    """``out/oracle_labels/<name>.png``: the soft ground-truth edge map of every DAPE target scene
    (:func:`stepreg.dape.edge_target`, the estimator's own training target), 8-bit like the pseudo
    labels: what a perfect estimator would write. Written once, atomically (temp dir + rename)."""
    labels = out / "oracle_labels"
    if labels.is_dir():
        return labels
    tmp = out / f".oracle_labels.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    dataset = _dape_target(s, seed)
    for i in range(len(dataset)):
        sample = dataset[i]
        edge = edge_target(sample["disp"][None])[0, 0]
        path = tmp / f"{sample['name']}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, np.round(edge.clamp(0, 1).numpy() * 255).astype(np.uint8))
    os.replace(tmp, labels)
    return labels


def _pretrained_ready(work: Path, s: Settings, seed: int) -> bool:
    out = _dape_dir(work, s, seed)
    return (out / "pretrained.pt").is_file() and (out / "pseudo_labels").is_dir()


def run_dape_cell(cell: Cell, s: Settings, results: Path, work: Path) -> Dict[str, Any]:
    out = _dape_dir(work, s, cell.seed)
    sets = eval_sets(s)
    pre_cell = dataclasses.replace(cell, setting="pretrained")
    extra: Dict[str, Any] = {}
    if cell.setting == "pretrained" or not _pretrained_ready(work, s, cell.seed):
        with held(results, pre_cell.id + ".artefacts"):
            if cell.setting == "pretrained" or not _pretrained_ready(work, s, cell.seed):
                done = dape_pretrain(s, cell.seed, work)
                if cell.setting == "pretrained":
                    extra = done
                else:
                    extra["pretrain_regenerated"] = {"digest": done["digest"]}
    model, objective = engine.prepare_model(s.dape_model, "tiny", s.dape_objective)
    ckpt = engine.load_training_checkpoint(out / "pretrained.pt")
    model.load_state_dict(ckpt["model"])
    extra["pretrained_digest"] = engine.parameter_digest(model)
    if cell.setting == "pretrained":
        t_eval = time.perf_counter()
        metrics = {"target": _metrics(engine.evaluate(model, sets["target"], iters=s.valid_iters))}
        return {**extra, "steps": s.dape_pretrain_steps, "metrics": metrics,
                "seconds_train": extra["curve"]["seconds"], "seconds_eval": time.perf_counter() - t_eval}
    labels = out / "pseudo_labels"
    if cell.oracle:
        with held(results, pre_cell.id + ".oracle"):
            labels = write_oracle_labels(s, cell.seed, out)
    target = engine.TrainingSet(_dape_target(s, cell.seed), augmentor=engine.build_augmentor(s.crop, sparse=True),
                           seed=cell.seed, edge_root=labels, sparsify="fixed",
                           sparsify_t=s.dape_sparsify_t, sparsify_keep=s.dape_sparsify_keep)
    density = float(np.mean([float(target[(0, i)]["valid"].float().mean()) for i in range(len(target))]))
    config = dataclasses.replace(objective.config, low_res=False)  # as the authors when fine-tuning
    module = engine.TrainingModule(model)
    module.train()
    engine.freeze_bn(module)
    t = cell.edge_t
    history = train(module, target, config=config, steps=s.dape_finetune_steps, batch_size=s.batch_size,
                    lr=s.dape_finetune_lr, iters=s.train_iters, seed=cell.seed + 1, weight_decay=s.weight_decay,
                    edge_t=t, edge_weight=s.dape_edge_weight,
                    log_every=s.log_every, label=cell.id)
    t_eval = time.perf_counter()
    metrics = {"target": _metrics(engine.evaluate(model, sets["target"], iters=s.valid_iters))}
    return {**extra, "steps": s.dape_finetune_steps, "objective_config": _config_dict(config), "edge_t": t,
            "edge_loss": t is not None, "labels": "oracle" if cell.oracle else "pseudo", "sparse_density": density, "curve": history, "metrics": metrics,
            "seconds_train": history["seconds"], "seconds_eval": time.perf_counter() - t_eval}


# --------------------------------------------------------------------------- per-step cost
TIMING = RESULTS / "timing.json"
TIMING_RUNS = (("raft_stereo", "baseline", 2), ("raft_stereo", "ros_dcb", 2), ("raft_stereo", "sru", 2),
               ("raft_stereo", "ros_dcb", 4), ("igev_stereo", "ros_dcb", 2), ("igev_stereo", "sru", 2))


def measure_cost(s: Settings, steps: int = 15) -> Dict[str, Any]:
    """Seconds per training step (data included) and per evaluation sample, to choose the
    step counts. The evaluation sets are run only for their timing (``evaluate``'s model
    time per sample): their errors are discarded, never printed or stored."""
    rows = []
    for model_name, objective, batch in TIMING_RUNS:
        engine.seed_everything(0)
        model, obj = engine.prepare_model(model_name, "tiny", objective)
        data = engine.TrainingSet(engine.build_dataset("synthetic", size=s.crop, num_samples=64, seed=0),
                             augmentor=engine.build_augmentor(s.crop, sparse=False), seed=0)
        module = engine.TrainingModule(model)
        module.train()
        engine.freeze_bn(module)
        hist = train(module, data, config=obj.config, steps=steps, batch_size=batch, lr=s.lr, iters=s.train_iters,
                     seed=0, log_every=steps, label=f"timing {model_name} {objective} B={batch}")
        row = {"model": model_name, "objective": objective, "batch_size": batch, "steps": steps,
               "seconds_per_step": hist["seconds_per_step"]}
        if objective == "ros_dcb" and batch == 2:
            sets = eval_sets(s)
            row["seconds_per_eval_sample"] = {name: engine.evaluate(model, data_, iters=s.valid_iters, max_samples=4).seconds
                                              for name, data_ in sets.items()}
        rows.append(row)
        print(row, flush=True)
    return {"machine": machine(), "command": command(), "crop": list(s.crop), "train_iters": s.train_iters,
            "valid_iters": s.valid_iters, "rows": rows,
            "measured_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


# --------------------------------------------------------------------------- the runner
def result_path(results: Path, cell: Cell) -> Path:
    return results / f"{cell.id}.json"


def run_cell(cell: Cell, s: Settings, results: Path, work: Path = WORK) -> Dict[str, Any]:
    """Run one cell and write its JSON (atomically)."""
    t0 = time.perf_counter()
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    print(f"cell {cell.id} ({s.name} grid) started {started}", flush=True)
    body = run_train_cell(cell, s) if cell.kind == "train" else run_dape_cell(cell, s, results, work)
    record = {
        "cell": cell.id, **dataclasses.asdict(cell), "grid": s.name, "settings": dataclasses.asdict(s),
        "started_utc": started, "wall_seconds": time.perf_counter() - t0, "machine": machine(),
        "command": command(), "reproduce": f"OMP_NUM_THREADS=1 python benchmarks/experiments.py "
                                           f"{'--quick ' if s.name == 'quick' else ''}--cell {cell.id}",
        **body,
    }
    _write_json(result_path(results, cell), record)
    print(f"cell {cell.id} done in {record['wall_seconds']:.0f} s", flush=True)
    return record


def _blocked(cell: Cell, s: Settings, results: Path, work: Path) -> bool:
    """A DAPE fine-tuning cell waits while another process builds its pre-trained model."""
    if cell.kind != "dape" or cell.setting == "pretrained" or _pretrained_ready(work, s, cell.seed):
        return False
    pre = dataclasses.replace(cell, setting="pretrained")
    return lock_holder(results, pre.id) is not None or lock_holder(results, pre.id + ".artefacts") is not None


def work_loop(cells: Sequence[Cell], s: Settings, results: Path, work: Path = WORK, *,
              deadline: Optional[float] = None, report: Optional[Path] = None, poll: float = 10.0) -> int:
    """Run every pending cell (skipping those with a JSON or claimed by another
    process); returns the number run here."""
    ran = 0
    failed: set = set()
    while True:
        if deadline is not None and time.time() >= deadline:
            print("deadline reached: no new cell started", flush=True)
            return ran
        pending = [c for c in cells if not result_path(results, c).exists() and c.id not in failed]
        if not pending:
            return ran
        claimed, waiting = None, False
        for c in pending:
            if _blocked(c, s, results, work):
                waiting = True
                continue
            if try_lock(results, c.id):
                if result_path(results, c).exists():  # finished meanwhile
                    unlock(results, c.id)
                    continue
                claimed = c
                break
        if claimed is None:
            if waiting:  # a DAPE pre-training runs elsewhere: wait for it
                time.sleep(poll)
                continue
            return ran  # everything left is being run by other processes
        try:
            run_cell(claimed, s, results, work)
            ran += 1
        except Exception:  # report it, leave the cell pending, go on with the others
            import traceback

            traceback.print_exc()
            print(f"cell {claimed.id} FAILED (left pending)", file=sys.stderr, flush=True)
            failed.add(claimed.id)
        finally:
            unlock(results, claimed.id)
        if report is not None:
            try:
                write_reports(s.name)
            except Exception:  # a report bug must not stop the grid
                import traceback

                traceback.print_exc()


def _parse_deadline(text: Optional[str]) -> Optional[float]:
    if not text:
        return None
    now = _dt.datetime.now(_dt.timezone.utc)
    hh, mm = (int(x) for x in text.split(":"))
    when = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
    if when < now - _dt.timedelta(hours=12):
        when += _dt.timedelta(days=1)
    return when.timestamp()


# --------------------------------------------------------------------------- results -> report
def load_results(results: Path) -> Dict[str, Dict[str, Any]]:
    out = {}
    for path in sorted(results.glob("*.json")):
        with contextlib.suppress(OSError, ValueError):
            rec = json.loads(path.read_text())
            if isinstance(rec, dict) and "cell" in rec:  # not timing.json
                out[rec["cell"]] = rec
    return out


def _stats(values: Sequence[float]) -> Tuple[float, float, int]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), (float(v.std(ddof=1)) if v.size > 1 else float("nan")), int(v.size)


def _ms(values: Sequence[float], digits: int = 3) -> str:
    if not values:
        return "pending"
    mean, std, n = _stats(values)
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if n > 1 else f"{mean:.{digits}f} (1 seed)"


def _diff(pairs: Sequence[Tuple[float, float]], digits: int = 3) -> str:
    """Paired differences (method − reference, same seed): mean ± std over seeds and a noise flag."""
    if not pairs:
        return "pending"
    d = [a - b for a, b in pairs]
    mean, std, n = _stats(d)
    if n < 2:
        return f"{mean:+.{digits}f} (1 seed, spread unknown)"
    flag = "within noise" if abs(mean) < std else ("lower error, beyond the spread" if mean < 0
                                                   else "higher error, beyond the spread")
    return f"{mean:+.{digits}f} ± {std:.{digits}f} ({flag})"


def _get(rec: Dict[str, Any], dataset: str, key: str) -> Optional[float]:
    return rec.get("metrics", {}).get(dataset, {}).get(key)


def _values(recs: Iterable[Dict[str, Any]], dataset: str, key: str) -> List[float]:
    return [v for v in (_get(r, dataset, key) for r in recs) if v is not None]


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


SET_COLUMNS = {
    "source": (("EPE", "px/epe"), (">3px %", "px/bad3"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe")),
    "target": (("EPE", "px/epe"), (">3px %", "px/bad3"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe")),
    "motorcycle": (("EPE", "px/epe"), (">2px %", "px/bad2"), ("EPE edge", "px/edge/epe"),
                   ("EPE flat", "px/flat/epe")),
}
SET_TITLES = {"source": "held-out source scenes (in-domain)", "target": "held-out target-domain scenes (cross-domain)",
              "motorcycle": "Motorcycle pair (zero-shot, real)"}
DIFF_COLUMNS = (("source", "px/epe", "Δ EPE source"), ("target", "px/epe", "Δ EPE target"),
                ("target", "px/bad3", "Δ >3px target"), ("motorcycle", "px/epe", "Δ EPE Motorcycle"),
                ("motorcycle", "px/bad2", "Δ >2px Motorcycle"))
DAPE_COLUMNS = (("EPE", "px/epe"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe"),
                (">3px %", "px/bad3"), (">3px % edge", "px/edge/bad3"), (">3px % flat", "px/flat/bad3"))


def _recs(res: Dict[str, Dict[str, Any]], cells: Iterable[Cell]) -> List[Dict[str, Any]]:
    return [res[c.id] for c in cells if c.id in res]


def _paired(res, cells_a: Sequence[Cell], cells_b: Sequence[Cell], dataset: str, key: str):
    by_seed_b = {c.seed: res[c.id] for c in cells_b if c.id in res}
    out = []
    for c in cells_a:
        if c.id in res and c.seed in by_seed_b:
            a, b = _get(res[c.id], dataset, key), _get(by_seed_b[c.seed], dataset, key)
            if a is not None and b is not None:
                out.append((a, b))
    return out


def _add_bar(bars: Dict[str, Tuple[List[float], List[float]]], name: str, values: Sequence[float]) -> None:
    """Append mean and std (0 for one seed, NaN mean when pending) of ``values`` to bar series ``name``."""
    mean, std, n = _stats(values) if values else (float("nan"), float("nan"), 0)
    means, stds = bars.setdefault(name, ([], []))
    means.append(mean)
    stds.append(std if n > 1 else 0.0)


def _summary_section(s: Settings, res) -> List[str]:
    """One row per claim of the paper the grid tests, with the paired difference that answers it."""
    rows = []

    def train_diff(model: str, objective: str, dataset: str, key: str, seeds: Sequence[int], m=None) -> str:
        cells = _train_cells(model, objective, seeds, m)
        base = _train_cells(model, "baseline", seeds)
        return _diff(_paired(res, cells, base, dataset, key), 2)

    if "generalisation" in s.experiments:
        claims = {("raft_stereo", "ros_dcb"): "ROS + DCB lowers RAFT-Stereo's error, also across domains (Table IV: "
                                              "SceneFlow >3px 3.96 → 3.42 %, Middlebury-half >2px 14.71 → 11.88 %)",
                  ("igev_stereo", "ros_dcb"): "ROS + DCB helps IGEV-Stereo too (Table IV)",
                  ("raft_stereo", "sru"): "SR-RAFT (ROS + DCB + SRU) beats RAFT-Stereo",
                  ("igev_stereo", "sru"): "SR-IGEV improves IGEV-Stereo zero-shot (Table VI)"}
        for (mo, ob), claim in claims.items():
            if mo in s.models and ob in s.objectives:
                rows.append([claim, f"{ob} − baseline, {MODEL_NAMES[mo]}",
                             train_diff(mo, ob, "source", "px/epe", s.seeds),
                             train_diff(mo, ob, "target", "px/epe", s.seeds),
                             train_diff(mo, ob, "motorcycle", "px/epe", s.seeds)])
    if "clip_range" in s.experiments:
        for m in s.clip_ms:
            rows.append(["the clip range m matters (Table I)" if m == s.clip_ms[0] else "",
                         f"ros_dcb m = {_fmt_m(m)} ({6 * m:g} px per update) − baseline, {MODEL_NAMES['raft_stereo']}",
                         train_diff("raft_stereo", "ros_dcb", "source", "px/epe", s.clip_seeds, m),
                         train_diff("raft_stereo", "ros_dcb", "target", "px/epe", s.clip_seeds, m),
                         train_diff("raft_stereo", "ros_dcb", "motorcycle", "px/epe", s.clip_seeds, m)])
    lines = ["## At a glance", "",
             "Δ EPE (px) = variant − reference trained with the same seed, mean ± std over seeds; negative = "
             "lower error. Source = held-out scenes of the training domain, target = the shifted synthetic domain, "
             "Motorcycle = the real pair, zero-shot.", ""]
    if rows:
        lines += [_table(["paper's claim", "comparison here", "Δ EPE source", "Δ EPE target", "Δ EPE Motorcycle"],
                         rows), ""]
    if "dape" in s.experiments:
        drows = []
        for k, (arm, ref, text) in enumerate(dape_comparisons(s)):
            cells = _dape_cells(s, arm)
            refs = _dape_cells(s, ref)
            drows.append(["DAPE's edge-aware loss lowers the error of sparse-GT fine-tuning, mostly at edges and "
                          "in texture-less regions (Tables VII-X)" if k == 0 else "",
                          f"{text}, {MODEL_NAMES[s.dape_model]}"]
                         + [_diff(_paired(res, cells, refs, "target", key), 2)
                            for key in ("px/epe", "px/edge/epe", "px/flat/epe")])
        lines += [_table(["paper's claim", "comparison here", "Δ EPE target", "Δ EPE target edge",
                          "Δ EPE target flat"], drows), ""]
        quality = [r["pseudo_labels"] for r in _recs(res, _dape_cells(s, "pretrained"))]
        if _empty_labels_warning(quality):
            lines += [f"The DAPE rows come with a caveat (section 3): the estimator's pseudo labels recall "
                      f"{100 * np.mean([q['recall'] for q in quality]):.1f} % of the edges, so they test the "
                      f"edge-aware term with nearly empty pseudo labels, not DAPE as the paper uses it.", ""]
    return lines


def _generalisation_section(s: Settings, res, plots: Path, rel: str) -> List[str]:
    lines = ["## 1. Generalisation: baseline vs ROS vs ROS + DCB vs SRU", ""]
    lines += [f"Trained on the synthetic source domain ({s.crop[0]}x{s.crop[1]}, {s.train_samples} scenes); "
              f"tiny RAFT-Stereo {s.steps_raft} steps (m = 5: targets clipped at 30 px per update), tiny IGEV-Stereo "
              f"{s.steps_igev} steps (m = 2: 12 px), batch {s.batch_size}; mean ± sample std over seeds "
              f"{', '.join(map(str, s.seeds))} (same seed = same initial weights, scenes and data order for every "
              f"objective). Errors in px / %; lower is better.", ""]
    for dataset, cols in SET_COLUMNS.items():
        lines += [f"### {SET_TITLES[dataset]}", ""]
        rows = []
        for mo in s.models:
            for ob in s.objectives:
                cells = _train_cells(mo, ob, s.seeds)
                recs = _recs(res, cells)
                rows.append([MODEL_NAMES[mo], ob, f"{len(recs)}/{len(cells)}"]
                            + [_ms(_values(recs, dataset, key)) for _, key in cols])
        lines += [_table(["model", "objective", "seeds done"] + [c[0] for c in cols], rows), ""]
    lines += ["### Differences vs baseline (paired by seed)", "",
              "Δ = method − baseline for the same seed; ± is the sample std of the per-seed differences; "
              "\"within noise\" when |mean Δ| < that std; negative = the method has lower error. With 2-3 seeds "
              "\"beyond the spread\" is a weak statement, not a significance test.", ""]
    rows = []
    for mo in s.models:
        base = _train_cells(mo, "baseline", s.seeds)
        for ob in s.objectives:
            if ob == "baseline":
                continue
            cells = _train_cells(mo, ob, s.seeds)
            rows.append([MODEL_NAMES[mo], ob] + [_diff(_paired(res, cells, base, d, k)) for d, k, _ in DIFF_COLUMNS])
    lines += [_table(["model", "objective"] + [c[2] for c in DIFF_COLUMNS], rows), ""]
    lines += ["### How often the ROS target was clipped", "",
              "Fraction of valid pixels whose full-resolution ROS target is clipped (|gt − prev| > 6 m) at each "
              "update of the training forward, trained model, on a fixed batch of held-out source scenes "
              "(mean over seeds, %). For baseline it is what ROS *would* clip (the baseline's targets are never "
              "clipped). Near 0 after update 1 means segmentation changed little beyond the first step.", ""]
    rows = []
    for mo in s.models:
        for ob in s.objectives:
            recs = _recs(res, _train_cells(mo, ob, s.seeds))
            fr = [r["clip_fraction"]["per_update"] for r in recs]
            cells = ["pending"] * s.train_iters if not fr else [f"{100 * v:.2f}" for v in np.mean(fr, axis=0)]
            rows.append([MODEL_NAMES[mo], ob, _fmt_m(model_spec(mo).default_m)] + cells)
    lines += [_table(["model", "objective", "m"] + [f"update {k + 1}" for k in range(s.train_iters)], rows), ""]
    for mo in s.models:
        series = {}
        for ob in s.objectives:
            curves = [r["curve"]["val"] for r in _recs(res, _train_cells(mo, ob, s.seeds))]
            if curves:
                n = min(len(c) for c in curves)
                series[ob] = ([p["step"] for p in curves[0][:n]],
                              list(np.mean([[p["epe"] for p in c[:n]] for c in curves], axis=0)))
        if series:
            name = f"learning_curve_{s.name}_{mo}.png"
            line_plot(plots / name, series, f"{MODEL_NAMES[mo]}: held-out source EPE during training "
                      f"({s.curve_samples} scenes, mean over seeds)", "step", "EPE (px)")
            lines += [f"![learning curves {mo}]({rel}/{name})", ""]
        groups, bars = [], {}
        for dataset in SET_COLUMNS:
            for region, key in (("all", "px/epe"), ("edge", "px/edge/epe"), ("flat", "px/flat/epe")):
                groups.append(f"{dataset[:6]} {region}")
                for ob in s.objectives:
                    recs = _recs(res, _train_cells(mo, ob, s.seeds))
                    _add_bar(bars, ob, _values(recs, dataset, key))
        if any(np.isfinite(x) for b in bars.values() for x in b[0]):
            name = f"regions_{s.name}_{mo}.png"
            bar_plot(plots / name, groups, bars, f"{MODEL_NAMES[mo]}: EPE per region (bars: ± std over seeds)",
                     "EPE (px)")
            lines += [f"![per-region errors {mo}]({rel}/{name})", ""]
    return lines


def _clip_section(s: Settings, res) -> List[str]:
    lines = ["## 2. Clip range m (ros_dcb, tiny RAFT-Stereo)", "",
             f"Seeds {', '.join(map(str, s.clip_seeds))}; m = 5 is the ros_dcb cell of experiment 1 (the same run). "
             "Per-update clip span 6 m px.", ""]
    rows = []
    for m in s.clip_ms:
        cells = _train_cells("raft_stereo", "ros_dcb", s.clip_seeds, m)
        recs = _recs(res, cells)
        fr = [r["clip_fraction"]["per_update"] for r in recs]
        rows.append([_fmt_m(m), f"{6 * m:g}", f"{len(recs)}/{len(cells)}", _ms(_values(recs, "source", "px/epe")),
                     _ms(_values(recs, "target", "px/epe")), _ms(_values(recs, "target", "px/bad3")),
                     _ms(_values(recs, "motorcycle", "px/epe")), _ms(_values(recs, "motorcycle", "px/bad2")),
                     "pending" if not fr else f"{100 * np.mean([f[0] for f in fr]):.1f} / "
                                              f"{100 * np.mean([f[1] for f in fr]):.1f}"])
    lines += [_table(["m", "span (px)", "seeds done", "EPE source", "EPE target", ">3px % target",
                      "EPE Motorcycle", ">2px % Motorcycle", "clipped % update 1 / 2"], rows), ""]
    base = _train_cells("raft_stereo", "baseline", s.clip_seeds)
    rows = []
    for m in s.clip_ms:
        cells = _train_cells("raft_stereo", "ros_dcb", s.clip_seeds, m)
        rows.append([_fmt_m(m)] + [_diff(_paired(res, cells, base, d, k)) for d, k, _ in DIFF_COLUMNS])
    lines += ["Differences vs the baseline cells of the same seeds (paired):", "",
              _table(["m"] + [c[2] for c in DIFF_COLUMNS], rows), ""]
    return lines


LOW_RECALL = 0.2  # below it the pseudo labels are "nearly empty" for the report


def _empty_labels_warning(quality: Sequence[Dict[str, float]]) -> str:
    """The caveat the DAPE results need when the estimator barely fires ('' otherwise)."""
    recall = float(np.mean([q["recall"] for q in quality])) if quality else float("nan")
    if not recall < LOW_RECALL:
        return ""
    return (f"**Caveat: the pre-trained edge estimator barely fires** (its pseudo labels recall "
            f"{100 * recall:.1f} % of the ground-truth edges). So (a) sparsification drops almost no pixel beyond "
            "the random half, (b) with t >= 0.25 the edge-aware term pulls the predicted edge map towards 'no edge' "
            "almost everywhere, i.e. it acts as a smoothness prior, and larger t changes almost nothing. These "
            "cells do not test the paper's claim, which relies on an estimator pre-trained on SceneFlow; they show "
            "what the term does with nearly empty pseudo labels.")


def _dape_section(s: Settings, res, plots: Path, rel: str) -> List[str]:
    lines = ["## 3. DAPE: fine-tuning on sparse target ground truth, without and with the edge-aware loss", "",
             f"Tiny {MODEL_NAMES[s.dape_model].split(' ')[0]} pre-trained with {s.dape_objective} + the edge estimator "
             f"on the source domain ({s.dape_pretrain_steps} steps, batch {s.batch_size}); pseudo labels for "
             f"{s.dape_target_samples} target scenes (seeded); their ground truth sparsified (pseudo-label edge "
             f">= {s.dape_sparsify_t:g} dropped, each other pixel kept with p = {s.dape_sparsify_keep:g}; one mask "
             f"per scene, identical for every arm); fine-tuned {s.dape_finetune_steps} steps at lr "
             f"{s.dape_finetune_lr:g} (low-res clip term off, as the authors), the same data order for every arm; "
             f"'edge t' adds stepreg.dape.edge_aware_loss (weight {s.dape_edge_weight:g}) with background "
             f"threshold t (pseudo edge <= t is supervised; t = 1 supervises every pixel). Evaluated on "
             f"{s.target_eval} held-out target scenes with dense ground truth. Seeds "
             f"{', '.join(map(str, s.dape_seeds))}.", ""]
    if s.dape_oracle:
        lines += ["**Oracle arms (a post-hoc diagnostic).** Added after the pre-trained estimator was seen to "
                  "barely fire (caveat below), before any oracle number existed; nothing else was changed. "
                  "`oracle-*` arms replace the pseudo labels by the ground truth's own soft edge map "
                  "(`stepreg.dape.edge_target`, the estimator's training target), for the sparsification (so the "
                  "true edge pixels are the ones dropped, as the paper's protocol intends) and for the "
                  f"edge-aware loss: `oracle-t{_fmt_m(s.dape_ts[0])}` vs `oracle-sparse` is DAPE with a perfect "
                  "estimator, an upper bound on what the edge-aware term can add here.", ""]
    rows = []
    for arm in dape_arms(s):
        cells = _dape_cells(s, arm)
        recs = _recs(res, cells)
        rows.append([arm, f"{len(recs)}/{len(cells)}"] + [_ms(_values(recs, "target", k)) for _, k in DAPE_COLUMNS])
    lines += [_table(["arm", "seeds done"] + [c[0] for c in DAPE_COLUMNS], rows), ""]
    quality = [r["pseudo_labels"] for r in _recs(res, _dape_cells(s, "pretrained"))]
    if quality:
        lines += [f"Pseudo labels (edge >= 0.25) vs ground-truth edges (Prewitt > 5) on the fine-tuning scenes: "
                  f"precision {_ms([q['precision'] for q in quality], 2)}, recall "
                  f"{_ms([q['recall'] for q in quality], 2)}.", ""]
        warning = _empty_labels_warning(quality)
        if warning:
            lines += [warning, ""]
    for sd in s.dape_seeds:
        pre = res.get(Cell("dape", s.dape_model, s.dape_objective, "pretrained", sd).id)
        for arm in dape_arms(s)[1:]:
            r = res.get(Cell("dape", s.dape_model, s.dape_objective, arm, sd).id)
            if pre and r and r.get("pretrained_digest") != pre.get("digest"):
                lines += [f"**Warning**: `{r['cell']}` started from a pre-trained model that differs from the one "
                          f"of `{pre['cell']}` (regenerated on another machine or thread count?).", ""]
    rows = []
    for arm, ref, _ in dape_comparisons(s):
        cells = _dape_cells(s, arm)
        refs = _dape_cells(s, ref)
        rows.append([arm, ref] + [_diff(_paired(res, cells, refs, "target", k)) for _, k in DAPE_COLUMNS])
    lines += ["Differences vs fine-tuning on the same sparse ground truth without the edge-aware loss (paired by "
              "seed; negative = lower error):", "",
              _table(["arm", "vs"] + [c[0] for c in DAPE_COLUMNS], rows), ""]
    groups = ["all", "edge", "flat"]
    bars = {}
    for arm in dape_arms(s):
        recs = _recs(res, _dape_cells(s, arm))
        for key in ("px/epe", "px/edge/epe", "px/flat/epe"):
            _add_bar(bars, arm, _values(recs, "target", key))
    if any(np.isfinite(x) for b in bars.values() for x in b[0]):
        name = f"dape_regions_{s.name}.png"
        bar_plot(plots / name, groups, bars, "DAPE: dense target EPE per region (± std over seeds)", "EPE (px)")
        lines += [f"![DAPE per-region errors]({rel}/{name})", ""]
    return lines


def _flattening(rec: Dict[str, Any]) -> str:
    val = rec.get("curve", {}).get("val") or []
    if len(val) < 3:
        return "-"
    end = val[-1]["step"]
    at = min(val, key=lambda p: abs(p["step"] - 0.7 * end))
    return f"{at['epe']:.2f} → {val[-1]['epe']:.2f}"


def _cells_section(s: Settings, res, results: Path, cells: Sequence[Cell]) -> List[str]:
    done = [c for c in cells if c.id in res]
    pending = [c for c in cells if c.id not in res]
    total = sum(res[c.id]["wall_seconds"] for c in done)
    lines = [f"## Cells ({len(done)} of {len(cells)} done, {total / 3600:.2f} CPU-hours so far)", ""]
    if pending:
        flag = " --quick" if s.name == "quick" else ""
        lines += [f"**Pending ({len(pending)})**: " + ", ".join(f"`{c.id}`" for c in pending), "",
                  f"Continue with `OMP_NUM_THREADS=1 python benchmarks/experiments.py{flag} --jobs 2` (finished cells "
                  f"are skipped; `--list` shows the grid, `--only EXPERIMENT` / `--seeds` restrict it).", ""]
    rows = []
    for c in done:
        r = res[c.id]
        rows.append([f"`{c.id}`", r.get("steps", ""), f"{r['wall_seconds']:.0f}",
                     f"{r.get('curve', {}).get('seconds_per_step', float('nan')):.3f}", _flattening(r),
                     r.get("started_utc", ""), f"`{r.get('command', '')}`"])
    if rows:
        lines += ["'source EPE 70 % → end': held-out source EPE (the learning-curve scenes) at 70 % of the steps and "
                  "at the end; a large drop means the curve had not flattened.", "",
                  _table(["cell", "steps", "wall s", "s/step", "source EPE 70 % → end", "started (UTC)", "command"],
                         rows), "",
                  "Each cell's JSON (`" + _show(results) + "/<cell>.json`) also holds its exact "
                  "settings, machine, torch version, learning curve (training loss parts every "
                  f"{s.log_every} steps, held-out source EPE every {s.curve_every} steps) and every metric "
                  "(`px/...` pixel-weighted, `img/...` per-image means, regions all / nocc / edge / flat). "
                  "Rerun one cell with the `reproduce` command it records.", ""]
    return lines


def _settings_section(s: Settings, res) -> List[str]:
    recs = list(res.values())
    machines = sorted({f"{r['machine']['cpu']} ({r['machine']['cores']} cores, {r['machine']['threads']} torch "
                       f"thread(s)), {r['machine']['platform']}" for r in recs})
    versions = sorted({f"torch {r['machine']['torch']}, numpy {r['machine']['numpy']}, "
                       f"Python {r['machine']['python']}" for r in recs})
    rows = [[k, f"`{v}`"] for k, v in dataclasses.asdict(s).items() if k not in ("name",)]
    lines = ["## Setup", "",
             "* Machine: " + ("; ".join(machines) or "(no cell yet)") + ".",
             "* Software: " + ("; ".join(versions) or "(no cell yet)") + ".",
             "* Models: `RAFTStereoConfig.tiny()` (0.26 M parameters) and `IGEVStereoConfig.tiny()`. "
             "**The tiny IGEV-Stereo starts from random weights**: upstream initialises its MobileNetV2 "
             "backbone from ImageNet, which cannot be downloaded here; so do all RAFT-Stereo runs (as upstream).",
             "* Data: `SyntheticStereo.source_domain()` for training (disparity 6-80 px at 128 px width, "
             "noise textures) and `target_domain()` for the cross-domain test (2-96 px, mixed/striped textures, "
             "more thin structures, 30 % textureless surfaces, blur and noise); held-out scenes use other seeds "
             "and are the same for every cell. Motorcycle: scikit-image's pair at the size it ships, "
             "741x500 = a quarter of Middlebury's full resolution, disparity as shipped (7-60 px, inside the "
             "source range; nothing rescaled); it has no occlusion mask, so 'all' = every pixel with ground truth.",
             "* Regions: edge / flat = ground-truth pixels on / off Prewitt disparity edges (> 5 px, "
             "`stepreg.metrics`).",
             "* Objectives: " + "; ".join(f"`{k}` = {v}" for k, v in engine.OBJECTIVES.items() if k != "reference") + ".",
             "* Recipe: `stepreg.training.build_optimizer` (AdamW, OneCycleLR, linear anneal), gradient clipping "
             "at 1.0, BatchNorm frozen, fp32, upstream-style augmentation (`build_augmentor`), "
             "`StepBatchSampler` data order.",
             "* Choice of steps: " + CHOICE_NOTE, "",
             "Hyperparameters, fixed in `benchmarks/experiments.py` (`Settings`) before any cross-domain number "
             "was seen, identical for every objective:", "", _table(["setting", "value"], rows), ""]
    if TIMING.is_file():
        tm = json.loads(TIMING.read_text())
        lines += [f"Per-step cost, measured before the step counts were chosen ({tm['measured_utc']}, "
                  f"`{tm['command']}`; {tm['crop'][0]}x{tm['crop'][1]}, {tm['train_iters']} updates, one thread, "
                  "data loading included; evaluation at "
                  f"{tm['valid_iters']} updates, model time per sample):", ""]
        rows = []
        for r in tm["rows"]:
            ev = r.get("seconds_per_eval_sample", {})
            rows.append([MODEL_NAMES[r["model"]], r["objective"], r["batch_size"], f"{r['seconds_per_step']:.3f}",
                         ", ".join(f"{k} {v:.2f}" for k, v in ev.items()) or "-"])
        lines += [_table(["model", "objective", "batch", "s/step", "s per eval sample"], rows), ""]
    speed = {}
    for r in recs:
        if r.get("kind") == "train" and r.get("curve", {}).get("seconds_per_step"):
            speed.setdefault((r["model"], r["objective"]), []).append(r["curve"]["seconds_per_step"])
    if speed:
        lines += ["Per-step cost measured in the cells (s/step incl. data, one thread; two cells ran side by side "
                  "on the 2 cores):", "",
                  _table(["model", "objective", "s/step (mean over cells)"],
                         [[MODEL_NAMES[k[0]], k[1], f"{np.mean(v):.3f}"] for k, v in sorted(speed.items())]), ""]
    return lines


def _show(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def report_text(s: Settings, results: Path, plots: Path, target: Path) -> str:
    res = load_results(results)
    rel = os.path.relpath(plots, target.parent)
    cells = grid(s)
    lines = [f"# Experiments{' (quick grid)' if s.name == 'quick' else ''}: does stepwise regression generalise "
             "better, and does DAPE sharpen edges?", "",
             "Generated by `benchmarks/experiments.py` from the JSONs in `" + _show(results) +
             "/` (issue 6). A small-scale test of the paper's claims (SR-Stereo & DAPE, Xiao & Zhao, "
             "IEEE T-ITS 2025: Tables I, IV, VI-X) with tiny models on procedural data on a 2-core CPU. It is "
             "not a reproduction of the paper's numbers: models are ~100x smaller, trained for minutes, on "
             "synthetic scenes. Every cell run is reported, including those where the method does not help.", ""]
    if s.name == "quick":
        lines += ["This is the `--quick` grid (a smoke test of the pipeline: one seed, a few hundred steps, small "
                  "evaluation sets). Its numbers say nothing about the methods; the full grid is in "
                  "`EXPERIMENTS.md` at the repository root.", ""]
    n_done = sum(c.id in res for c in cells)
    lines += [f"**Status: {n_done} of {len(cells)} cells done** (the pending ones are listed under 'Cells' at the "
              f"end, with the command that continues the grid). Tables show 'pending' where a cell has not run "
              f"and 'n/N' seeds done per row.", ""]
    lines += ["## Limits (read before the numbers)", "",
              "* Scale: 0.26 M-parameter models, 64x128 procedural scenes, minutes of training per cell. An effect "
              "(or its absence) here need not hold for the published models trained on SceneFlow for days.",
              "* The target domain is a designed shift of the same renderer (disparity range, textures, blur, "
              "noise), not a real dataset; Motorcycle is one real image, so its numbers are those of one "
              "image and their only uncertainty measure is the spread over training seeds.",
              "* Seeds: 2-3 per cell. The spread is the sample std of the per-seed paired differences; with so few "
              "seeds it is itself uncertain (\"within noise\" is a plain flag, not a test). A cell with one seed "
              "has no spread at all.",
              "* The tiny IGEV-Stereo starts from random weights (upstream: ImageNet MobileNetV2).", ""]
    lines += _summary_section(s, res)
    lines += _settings_section(s, res)
    if "generalisation" in s.experiments:
        lines += _generalisation_section(s, res, plots, rel)
    if "clip_range" in s.experiments:
        lines += _clip_section(s, res)
    if "dape" in s.experiments:
        lines += _dape_section(s, res, plots, rel)
    lines += _cells_section(s, res, results, cells)
    if s.name == "full":
        lines += ["## Quick grid", "", "`python benchmarks/experiments.py --quick` (a smoke test of this pipeline, "
                  "<= 10 min) writes its JSONs and report to `benchmarks/results/quick/`, which is not committed "
                  "and never mixes with the full grid.", ""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(s: Settings, results: Path, target: Path) -> Path:
    """EXPERIMENTS.md for grid ``s`` from the JSONs in ``results``, written to
    ``target`` (plots in ``results/plots/``)."""
    _write_text(target, report_text(s, results, results / "plots", target))
    return target


def write_reports(grid_name: Optional[str] = None) -> None:
    """The quick grid's report (benchmarks/results/quick/EXPERIMENTS.md, when it has
    results) and/or the full grid's (EXPERIMENTS.md at the repository root):
    ``grid_name`` "quick" or "full" writes only that one, None both."""
    if grid_name in (None, "quick") and any(QUICK_RESULTS.glob("*.json")):
        write_report(QUICK, QUICK_RESULTS, QUICK_RESULTS / "EXPERIMENTS.md")
    if grid_name in (None, "full"):
        write_report(FULL, RESULTS, REPORT)


# --------------------------------------------------------------------------- plots (Pillow; no matplotlib here)
_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (140, 86, 75),
            (227, 119, 194), (127, 127, 127)]


def _canvas(title: str, size=(760, 420)):
    from PIL import Image, ImageDraw, ImageFont

    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    draw.text((10, 6), title, fill="black", font=font)
    return img, draw, font


def _axes(draw, font, box, lo: float, hi: float, ylabel: str) -> None:
    x0, y0, x1, y1 = box
    draw.rectangle(box, outline="black")
    for k in range(6):
        v = lo + (hi - lo) * k / 5
        y = y1 - (y1 - y0) * k / 5
        draw.line([(x0 - 4, y), (x0, y)], fill="black")
        draw.text((4, y - 6), f"{v:.3g}", fill="black", font=font)
    draw.text((4, y0 - 16), ylabel, fill="black", font=font)


def _range(values: Iterable[float]) -> Tuple[float, float]:
    v = [x for x in values if x is not None and np.isfinite(x)]
    if not v:
        return 0.0, 1.0
    lo, hi = min(0.0, min(v)), max(v)
    return lo, (hi * 1.08 if hi > lo else lo + 1.0)


def line_plot(path: Path, series: Dict[str, Tuple[Sequence[float], Sequence[float]]], title: str, xlabel: str,
              ylabel: str) -> None:
    img, draw, font = _canvas(title)
    box = (60, 40, 600, 380)
    lo, hi = _range(y for _, ys in series.values() for y in ys)
    xmax = max((max(xs) for xs, _ in series.values() if len(xs)), default=1) or 1
    _axes(draw, font, box, lo, hi, ylabel)
    x0, y0, x1, y1 = box
    for k in range(6):
        x = x0 + (x1 - x0) * k / 5
        draw.text((x - 10, y1 + 4), f"{xmax * k / 5:.0f}", fill="black", font=font)
    draw.text(((x0 + x1) / 2, y1 + 20), xlabel, fill="black", font=font)
    for i, (name, (xs, ys)) in enumerate(series.items()):
        col = _COLOURS[i % len(_COLOURS)]
        pts = [(x0 + (x1 - x0) * x / xmax, y1 - (y1 - y0) * (y - lo) / (hi - lo)) for x, y in zip(xs, ys)]
        if len(pts) > 1:
            draw.line(pts, fill=col, width=2)
        draw.line([(615, 50 + 18 * i), (640, 50 + 18 * i)], fill=col, width=3)
        draw.text((645, 44 + 18 * i), name, fill="black", font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def bar_plot(path: Path, groups: Sequence[str], bars: Dict[str, Tuple[Sequence[float], Sequence[float]]],
             title: str, ylabel: str) -> None:
    img, draw, font = _canvas(title, size=(max(760, 70 * len(groups) + 200), 420))
    x1 = img.size[0] - 160
    box = (60, 40, x1, 370)
    lo, hi = _range(m + (s if np.isfinite(s) else 0) for ms, ss in bars.values() for m, s in zip(ms, ss))
    _axes(draw, font, box, lo, hi, ylabel)
    x0, y0, _, y1 = box
    gw = (x1 - x0) / max(len(groups), 1)
    bw = gw * 0.8 / max(len(bars), 1)
    to_y = lambda v: y1 - (y1 - y0) * (v - lo) / (hi - lo)
    for g, name in enumerate(groups):
        draw.text((x0 + g * gw + 4, y1 + 6), name, fill="black", font=font)
    for i, (name, (means, stds)) in enumerate(bars.items()):
        col = _COLOURS[i % len(_COLOURS)]
        for g, (m, s) in enumerate(zip(means, stds)):
            if not np.isfinite(m):
                continue
            left = x0 + g * gw + gw * 0.1 + i * bw
            draw.rectangle([left, to_y(m), left + bw - 1, to_y(lo)], fill=col)
            if np.isfinite(s) and s > 0:
                cx = left + bw / 2
                draw.line([(cx, to_y(m - s)), (cx, to_y(m + s))], fill="black", width=1)
                draw.line([(cx - 3, to_y(m + s)), (cx + 3, to_y(m + s))], fill="black")
                draw.line([(cx - 3, to_y(m - s)), (cx + 3, to_y(m - s))], fill="black")
        draw.rectangle([x1 + 15, 46 + 18 * i, x1 + 35, 58 + 18 * i], fill=col)
        draw.text((x1 + 40, 46 + 18 * i), name, fill="black", font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


# --------------------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the reduced grid (results in benchmarks/results/quick/)")
    p.add_argument("--only", nargs="+", choices=EXPERIMENTS, default=None, metavar="EXPERIMENT",
                   help=f"run only these experiments ({', '.join(EXPERIMENTS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="run only these seeds")
    p.add_argument("--cell", nargs="+", default=None, metavar="ID", help="run these cells (ids as --list prints)")
    p.add_argument("--list", action="store_true", help="print the grid with done / running / pending and exit")
    p.add_argument("--report", action="store_true", help="regenerate EXPERIMENTS.md from the JSONs and exit")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes, each --threads threads (default: as many as the CPUs "
                        "this process may use allow, at least 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    p.add_argument("--deadline", default=None, metavar="HH:MM",
                   help="start no new cell after this UTC time (cells running then finish)")
    p.add_argument("--timing", action="store_true",
                   help=f"measure the per-step cost of the tiny models (writes {TIMING.relative_to(ROOT)})")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p


def preload() -> None:
    """Import now every module a cell might import lazily (the models' packages), so
    that a worker running for hours keeps one consistent version of the code even
    when the working tree is edited meanwhile (it then runs the code of its start)."""
    for name in ("stepreg.adapters.raft_stereo", "stepreg.adapters.igev_stereo", "stepreg.engine"):
        importlib.import_module(name)


def default_jobs(threads: int = 1) -> int:
    """Workers that fit the CPUs this process may run on (its affinity mask), ``threads`` each."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, cpus // max(1, threads))


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    s = QUICK if args.quick else FULL
    results = QUICK_RESULTS if args.quick else RESULTS
    if args.report:
        write_reports()
        print(f"wrote {REPORT}" + (f" and {QUICK_RESULTS / 'EXPERIMENTS.md'}" if any(QUICK_RESULTS.glob('*.json'))
                                    else ""))
        return 0
    if args.cell:
        try:
            cells = [Cell.parse(c) for c in args.cell]
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    else:
        cells = grid(s, args.only, args.seeds)
    if args.list:
        for c in cells:
            state = ("done" if result_path(results, c).exists()
                     else "running" if lock_holder(results, c.id) is not None else "pending")
            print(f"{state:<8} {c.id}")
        done = sum(result_path(results, c).exists() for c in cells)
        print(f"{done} of {len(cells)} cells done ({s.name} grid, {results})")
        return 0
    if args.jobs is None:
        args.jobs = default_jobs(args.threads)
    if args.jobs < 1 or args.threads < 1:
        print("error: --jobs and --threads must be >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    if args.timing:
        _write_json(TIMING, measure_cost(FULL))
        print(f"wrote {TIMING}")
        return 0
    deadline = _parse_deadline(args.deadline)
    if args.jobs > 1 and not args.worker:
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads),
               "PYTHONUNBUFFERED": "1", "STEPREG_EXPERIMENTS_COMMAND": command()}
        argv = [a for a in (sys.argv[1:] if argv is None else argv)]
        procs = []
        for k in range(args.jobs):
            procs.append(subprocess.Popen([sys.executable, str(Path(__file__).resolve()), *argv, "--worker"],
                                          cwd=ROOT, env=env))
            time.sleep(2.0)  # let the first worker claim its cell
        codes = [p.wait() for p in procs]
        write_reports(s.name)
        return max(codes)
    preload()
    t0 = time.perf_counter()
    ran = work_loop(cells, s, results, WORK, deadline=deadline, report=REPORT)
    write_reports(s.name)
    print(f"{ran} cell(s) run here in {time.perf_counter() - t0:.0f} s; report: "
          f"{QUICK_RESULTS / 'EXPERIMENTS.md' if args.quick else REPORT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
