"""The study's fixed design (PLAN.md states the same in words; nothing here changes after
the first result: an amendment is a new, dated section of PLAN.md and a new field here with
its default keeping the registered behaviour).

Folders under the results root (``benchmarks/results/v3``):

* ``tuning/<arm>/lr<lr>_w<warmup>/seed<k>/``: the recipe search (tuning seeds, tuning scenes);
* ``tuning/selection.json``: the recipe each arm gets, by the registered rule;
* ``<arm>/seed<k>/``: main and secondary runs (study seeds, study scenes);
* ``dape/<inputs>/seed<k>/``: DAPE's edge estimator on the frozen ros_dcb study models.

Each run folder holds ``log.jsonl`` (training-loss windows and every evaluation point),
``result.json`` (every endpoint, the settings, timings, versions, the commit) and the final
``model.pt`` (a stepreg checkpoint, fp16 weights: ``examples/predict.py --checkpoint``) or,
for DAPE, ``estimator.pt``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

# The synthetic evaluation sets (engine.build_dataset names, split "val") and the real pair.
EVAL_SETS: Dict[str, str] = {"in_domain": "synthetic", "photo_val": "synthetic_val", "target": "synthetic_target"}
SET_TITLES = {"in_domain": "in-domain (held-out source scenes)", "photo_val": "held-out photos (synthetic_val)",
              "target": "shifted domain (synthetic_target)", "motorcycle": "Motorcycle (real pair, zero-shot)"}
MAIN_ARMS = ("baseline", "ros_dcb")
# Secondary training arms: (arm = engine objective, the main arm whose selected recipe it uses).
SECONDARY_ARMS: Tuple[Tuple[str, str], ...] = (("ros_target", "baseline"), ("sru", "ros_dcb"))
DAPE_INPUTS = ("rgb_disp", "rgb")


@dataclass(frozen=True)
class Design:
    """Every setting of the study. ``FULL`` is the registered study, ``TINY`` a miniature
    with the same code paths (tests and smoke runs; its numbers mean nothing)."""

    name: str = "full"
    model: str = "raft_stereo"
    preset: str = "tiny"
    crop: Tuple[int, int] = (64, 128)
    batch_size: int = 4
    train_iters: int = 8
    valid_iters: int = 16
    weight_decay: float = 1e-5
    extra_steps: int = 100              # OneCycleLR over steps + 100, as upstream and the demo
    train_samples: int = 100_000        # fresh scenes: a run never repeats one
    # tuning: the same grid, seeds, horizon and rule for both main arms
    grid_lr: Tuple[float, ...] = (1e-3, 2e-3, 3e-3)
    grid_warmup: Tuple[float, ...] = (0.1, 0.25)
    tune_seeds: Tuple[int, ...] = (50, 51)
    tune_steps: int = 400
    tune_scene_seed: int = 8000         # tuning evaluation scenes (split "val"): not the study's
    tune_sets: Tuple[str, ...] = ("in_domain", "photo_val")
    tie: float = 0.005                  # mean in-domain ratios within this of the best are tied
    # the study
    study_seeds: Tuple[int, ...] = tuple(range(100, 108))
    study_steps: int = 3000
    eval_at: Tuple[int, ...] = (360, 1000, 2000, 3000)
    study_scene_seed: int = 7000        # the study's evaluation scenes (split "val")
    study_sets: Tuple[str, ...] = ("in_domain", "photo_val", "target", "motorcycle")
    eval_scenes: int = 48               # per synthetic set
    secondary_seeds: Tuple[int, ...] = (100, 101, 102)
    dape_seeds: Tuple[int, ...] = (100, 101, 102)
    # DAPE estimator (the v2 grid's settings: benchmarks/experiments/grid.py Settings)
    estimator_steps: int = 1200
    estimator_scenes: int = 512
    dape_target_samples: int = 128
    # bookkeeping
    ckpt_every: int = 200
    loss_window: int = 50
    budget_cpu_hours: float = 12.0
    # measured before the plan (PLAN.md, "Budget"): seconds per training step, one thread
    planned_s_per_step: Tuple[Tuple[str, float], ...] = (("baseline", 0.542), ("ros_dcb", 0.542),
                                                        ("ros_target", 0.542), ("sru", 0.74))
    planned_eval_s: float = 18.0        # one evaluation point of a main run (3 x 48 scenes + Motorcycle)
    planned_dape_s: float = 240.0       # one DAPE estimator run

    def s_per_step(self, arm: str) -> float:
        return dict(self.planned_s_per_step)[arm]


FULL = Design()
TINY = Design(name="tiny", grid_lr=(2e-3, 3e-3), grid_warmup=(0.25,), tune_seeds=(50, 51), tune_steps=6,
              study_seeds=(100, 101), study_steps=10, eval_at=(4, 10), eval_scenes=2, secondary_seeds=(100,),
              dape_seeds=(100,), estimator_steps=4, estimator_scenes=4, dape_target_samples=2, ckpt_every=4,
              loss_window=2, train_samples=1000)


def setting_name(lr: float, warmup: float) -> str:
    return f"lr{lr:g}_w{warmup:g}"


@dataclass(frozen=True)
class Run:
    """One run: ``stage`` is ``tuning``, ``main``, ``secondary`` or ``dape``; ``arm`` an
    engine objective (training) or a DAPE estimator input (``rgb_disp`` / ``rgb``)."""

    stage: str
    arm: str
    seed: int
    steps: int
    lr: Optional[float] = None
    warmup: Optional[float] = None

    @property
    def folder(self) -> str:
        if self.stage == "tuning":
            return f"tuning/{self.arm}/{setting_name(self.lr, self.warmup)}/seed{self.seed}"
        if self.stage == "dape":
            return f"dape/{self.arm}/seed{self.seed}"
        return f"{self.arm}/seed{self.seed}"

    @property
    def objective(self) -> str:
        return "ros_dcb" if self.stage == "dape" else self.arm

    def eval_points(self, d: Design) -> Tuple[int, ...]:
        return (self.steps,) if self.stage == "tuning" else d.eval_at

    def scene_seed(self, d: Design) -> int:
        return d.tune_scene_seed if self.stage == "tuning" else d.study_scene_seed

    def sets(self, d: Design) -> Tuple[str, ...]:
        return d.tune_sets if self.stage == "tuning" else d.study_sets


def tuning_runs(d: Design) -> List[Run]:
    """Seed-major, then arm, then the grid: an interrupted search has compared both arms alike."""
    return [Run("tuning", arm, seed, d.tune_steps, lr, w)
            for seed in d.tune_seeds for arm in MAIN_ARMS for lr in d.grid_lr for w in d.grid_warmup]


def main_runs(d: Design, selection: Dict[str, Dict[str, float]]) -> List[Run]:
    """Paired by seed, baseline first: every finished pair is usable."""
    return [Run("main", arm, seed, d.study_steps, selection[arm]["lr"], selection[arm]["warmup"])
            for seed in d.study_seeds for arm in MAIN_ARMS]


def dape_runs(d: Design) -> List[Run]:
    return [Run("dape", inputs, seed, d.estimator_steps) for seed in d.dape_seeds for inputs in DAPE_INPUTS]


def secondary_runs(d: Design, selection: Dict[str, Dict[str, float]]) -> List[Run]:
    """Arm-major: every ros_target seed, then every sru seed (the budget cuts from the end)."""
    return [Run("secondary", arm, seed, d.study_steps, selection[ref]["lr"], selection[ref]["warmup"])
            for arm, ref in SECONDARY_ARMS for seed in d.secondary_seeds]
