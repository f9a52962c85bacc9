"""The grid: every setting (fixed in code before any cross-domain number existed) and every cell.

A *cell* is one run with one JSON:

* ``train__<model>__<objective>__m<m>__seed<s>``: trained on the synthetic source
  domain, evaluated in-domain, on held-out photos, on the target domain and on the
  Motorcycle pair (experiments 1 and 2; m = 5 ros_dcb cells serve both);
* ``dape__<model>__<objective>__est-<loss>__seed<s>``: DAPE's edge estimator
  pre-trained on that seed's frozen ros_dcb model (``est-authors``: the authors'
  loss; ``est-bce<share>``: the class-weighted one), its pseudo labels scored on
  held-out source scenes (the share is chosen there) and on the target scenes;
* ``dape__<model>__<objective>__<arm>__seed<s>``: fine-tuning arms on sparse target
  ground truth (``sparse``, ``edge-t<t>``, ``oracle-sparse``, ``oracle-t<t>``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

EXPERIMENTS = ("generalisation", "clip_range", "dape")
MODEL_NAMES = {"raft_stereo": "RAFT-Stereo (tiny)", "igev_stereo": "IGEV-Stereo (tiny)"}
# The four evaluation sets of every cell: engine.build_dataset names (split "val") and the real pair.
EVAL_SETS = {"source": "synthetic", "photo_val": "synthetic_val", "target": "synthetic_target"}
SET_TITLES = {"source": "in-domain (held-out source scenes)", "photo_val": "held-out photos (synthetic_val)",
              "target": "target domain (synthetic_target)", "motorcycle": "Motorcycle (real pair, zero-shot)"}


@dataclass(frozen=True)
class Settings:
    """Every hyperparameter of a grid, identical for every objective and arm.

    The recipe (crop, batch, lr, OneCycleLR's ``extra_steps``, updates, no augmentation,
    fresh scenes, one thread) is the recipe study's (benchmarks/recipe.py); ``steps``,
    ``finetune_steps`` and ``num_workers`` were chosen from the pilot (in-domain only,
    see :mod:`benchmarks.experiments.pilot` and the report's settings section)."""

    name: str
    model: str = "raft_stereo"
    preset: str = "tiny"
    crop: Tuple[int, int] = (64, 128)        # items: 64x128 windows of 256-wide virtual scenes
    batch_size: int = 4
    lr: float = 2e-3                         # OneCycleLR peak (AdamW, upstream recipe)
    extra_steps: int = 100                   # OneCycleLR over steps + 100, as upstream
    weight_decay: float = 1e-5
    train_iters: int = 8
    valid_iters: int = 16
    train_samples: int = 100_000             # fresh scenes: a run never repeats one
    num_workers: int = 0                     # DataLoader workers per job (pilot: none is faster two-by-two)
    steps: int = 600                         # training cells (set from the pilot and the budget: STEP_CHOICE)
    eval_samples: int = 32                   # per synthetic evaluation set (split "val", seed 0)
    real_width: int = 256                    # real pairs: the model sees them at the training scene width
    motorcycle: bool = True
    curve_points: int = 6                    # learning curve: in-domain EPE at 6 evenly spaced steps (+ step 0)
    clip_batch: int = 8                      # held-out source scenes of the clip-fraction probe
    objectives: Tuple[str, ...] = ("baseline", "ros", "ros_dcb", "sru")
    seeds: Tuple[int, ...] = (0, 1, 2)
    clip_ms: Tuple[float, ...] = (1.0, 2.0, 3.0, 5.0)
    clip_seeds: Tuple[int, ...] = (0, 1)         # 2 seeds (the budget)
    # DAPE (experiment 3): the pre-trained model is the seed's ros_dcb m = 5 cell.
    dape_objective: str = "ros_dcb"
    dape_seeds: Tuple[int, ...] = (0, 1, 2)
    estimator_steps: int = 1200              # as the probe (benchmarks/edge_probe.py)
    estimator_batch: int = 4                 # the probe: 8; 4 halves the cost (0.55 s/step at 8, one job)
    estimator_scenes: int = 512              # fixed source scenes it trains on (the probe: 256)
    estimator_lr: float = 2e-3
    estimator_shares: Tuple[float, ...] = (0.1, 0.2, 0.3, 0.5)  # edge_estimator_bce_loss positive_share candidates
    share_seed: int = 0                      # the share is chosen once, on this seed's estimators, then fixed
    estimator_select: int = 64               # held-out *source* scenes on which the share is chosen
    label_t: float = 0.25                    # pseudo label = estimator edge >= t (the authors' 0.25)
    label_bar: Tuple[float, float] = (0.6, 0.6)  # precision, recall the pseudo labels must reach on target
    dape_target_samples: int = 128           # target scenes labelled, sparsified and fine-tuned on
    finetune_steps: int = 200                # as examples/dape.py (STEP_CHOICE)
    finetune_lr: float = 2e-4                # a tenth of the training peak (not tuned)
    finetune_curve_points: int = 5
    dape_ts: Tuple[float, ...] = (0.25, 0.5, 1.0)
    dape_edge_weight: float = 1.0
    sparsify_t: float = 0.25                 # sparsification: edge >= t dropped ...
    sparsify_keep: float = 0.5               # ... and each remaining pixel kept with p = 0.5
    dape_oracle: bool = True
    experiments: Tuple[str, ...] = EXPERIMENTS
    notes: Tuple[str, ...] = field(default=(), compare=False)


FULL = Settings(name="full")
QUICK = Settings(
    name="quick", steps=60, eval_samples=8, curve_points=3, clip_batch=4, objectives=("baseline", "ros_dcb"),
    seeds=(0,), clip_ms=(2.0, 5.0), clip_seeds=(0,), dape_seeds=(0,), estimator_steps=60, estimator_scenes=32, estimator_shares=(0.2,),
    estimator_select=8, dape_target_samples=16, finetune_steps=20, finetune_curve_points=2, dape_ts=(0.25,),
    motorcycle=True,
)


def fmt_m(m: float) -> str:
    return f"{m:g}"


@dataclass(frozen=True)
class Cell:
    kind: str            # "train" | "dape"
    model: str
    objective: str
    setting: str         # "m5" | "est-authors", "est-bce0.2" | "sparse", "edge-t0.25", "oracle-t0.25" ...
    seed: int

    @property
    def id(self) -> str:
        return f"{self.kind}__{self.model}__{self.objective}__{self.setting}__seed{self.seed}"

    @property
    def m(self) -> Optional[float]:
        return float(self.setting[1:]) if self.kind == "train" else None

    @property
    def estimator(self) -> Optional[str]:
        """``"authors"``, ``"bce<share>"`` (a candidate share) or ``"bce"`` (the share chosen on
        ``share_seed``) for an estimator cell, else None."""
        return self.setting[4:] if self.setting.startswith("est-") else None

    @property
    def share(self) -> Optional[float]:
        """The candidate share of an ``est-bce<share>`` cell (None for ``est-bce``: chosen at run time)."""
        est = self.estimator
        return float(est[3:]) if est and est.startswith("bce") and len(est) > 3 else None

    @property
    def edge_t(self) -> Optional[float]:
        """The edge-aware loss's t of a fine-tuning arm; None without the loss."""
        return float(self.setting.split("-t", 1)[1]) if self.setting.startswith(("edge-t", "oracle-t")) else None

    @property
    def oracle(self) -> bool:
        return self.setting.startswith("oracle")

    @property
    def arm(self) -> bool:
        """A DAPE fine-tuning arm (not an estimator cell)."""
        return self.kind == "dape" and self.estimator is None

    @classmethod
    def parse(cls, cell_id: str) -> "Cell":
        parts = cell_id.split("__")
        if len(parts) != 5 or parts[0] not in ("train", "dape") or not parts[4].startswith("seed"):
            raise ValueError(f"not a cell id: {cell_id!r}")
        return cls(parts[0], parts[1], parts[2], parts[3], int(parts[4][4:]))


def train_cell(s: Settings, objective: str, seed: int, m: float = 5.0) -> Cell:
    return Cell("train", s.model, objective, "m" + fmt_m(m), seed)


def train_cells(s: Settings, objective: str, seeds: Sequence[int], m: float = 5.0) -> List[Cell]:
    return [train_cell(s, objective, sd, m) for sd in seeds]


def pretrained_cell(s: Settings, seed: int) -> Cell:
    """The training cell whose checkpoint DAPE starts from (ros_dcb, m = 5)."""
    return train_cell(s, s.dape_objective, seed, 5.0)


def estimator_settings(s: Settings, seed: int) -> List[str]:
    """The authors' estimator and the class-weighted one: every candidate share on ``share_seed``
    (where the share is chosen), the chosen one (``est-bce``) on the other seeds."""
    if seed == s.share_seed:
        return ["est-authors"] + [f"est-bce{fmt_m(x)}" for x in s.estimator_shares]
    return ["est-authors", "est-bce"]


def share_cells(s: Settings) -> List["Cell"]:
    """The candidate-share estimator cells the share is chosen from."""
    return [dape_cell(s, e, s.share_seed) for e in estimator_settings(s, s.share_seed)[1:]]


def dape_arms(s: Settings) -> List[str]:
    oracle = ["oracle-sparse", f"oracle-t{fmt_m(s.dape_ts[0])}"] if s.dape_oracle else []
    return ["sparse"] + [f"edge-t{fmt_m(t)}" for t in s.dape_ts] + oracle


def dape_cell(s: Settings, setting: str, seed: int) -> Cell:
    return Cell("dape", s.model, s.dape_objective, setting, seed)


def dape_cells(s: Settings, setting: str, seeds: Optional[Sequence[int]] = None) -> List[Cell]:
    return [dape_cell(s, setting, sd) for sd in (s.dape_seeds if seeds is None else seeds)]


def dape_comparisons(s: Settings) -> List[Tuple[str, str, str]]:
    """``(arm, reference, description)``: each ``edge-t*`` vs ``sparse``; the oracle arm vs ``oracle-sparse``."""
    out = [(f"edge-t{fmt_m(t)}", "sparse", f"+ edge-aware loss t = {t:g} − sparse only") for t in s.dape_ts]
    if s.dape_oracle:
        t0 = fmt_m(s.dape_ts[0])
        out.append((f"oracle-t{t0}", "oracle-sparse", f"oracle edges: + edge-aware loss t = {t0} − sparse only"))
    return out


def grid(s: Settings, only: Optional[Sequence[str]] = None, seeds: Optional[Sequence[int]] = None) -> List[Cell]:
    """Every cell in run order, most important first (a grid cut short leaves the headline
    complete): the generalisation cells seed by seed (ros_dcb first: DAPE starts from it),
    then DAPE (the share-choice seed's estimators first), then the clip range."""
    wanted = [e for e in s.experiments if only is None or e in only]
    use = lambda sd: seeds is None or sd in seeds  # noqa: E731
    order = [s.dape_objective] + [o for o in s.objectives if o != s.dape_objective]
    cells: List[Cell] = []
    if "generalisation" in wanted:
        cells += [train_cell(s, ob, sd) for sd in s.seeds if use(sd) for ob in order if ob in s.objectives]
    if "dape" in wanted:
        dseeds = [sd for sd in s.dape_seeds if use(sd)]
        dseeds = sorted(dseeds, key=lambda sd: sd != s.share_seed)
        for sd in dseeds:
            cells += [pretrained_cell(s, sd)] + [dape_cell(s, e, sd) for e in estimator_settings(s, sd)]
        for sd in dseeds:
            cells += [dape_cell(s, a, sd) for a in dape_arms(s)]
    if "clip_range" in wanted:
        cells += [train_cell(s, s.dape_objective, sd, m) for sd in s.clip_seeds if use(sd) for m in s.clip_ms]
    return list(dict.fromkeys(cells))


def dependencies(s: Settings, cell: Cell) -> List[Cell]:
    """Cells whose results (checkpoint, share choice, labels) ``cell`` needs first."""
    if cell.kind != "dape":
        return []
    pre = [pretrained_cell(s, cell.seed)]
    if cell.oracle or cell.estimator in ("authors",) or cell.share is not None:
        return pre
    if cell.estimator == "bce":
        return pre + share_cells(s)
    own = [dape_cell(s, e, cell.seed) for e in estimator_settings(s, cell.seed)]
    return list(dict.fromkeys(pre + own + share_cells(s)))


# Why these step counts: written after the pilot (in-domain numbers only) and before any cell's
# cross-domain number existed. Placeholders are filled from the pilot's JSONs by pilot_report.choice_values.
STEP_CHOICE = (
    "*Step cost* (pilot timing: two jobs side by side, one torch thread each). A training step of the tiny "
    "RAFT-Stereo at batch 4 took {wall_train_baseline} s (baseline), {wall_train_ros_dcb} s (ros_dcb) and "
    "{wall_train_sru} s (+ SRU) of wall time, and as much CPU time of its job ({cpu_train_baseline} s for the "
    "baseline); a fine-tuning step with the edge-aware term {wall_finetune_edge} s; an estimator step (batch "
    "{estimator_batch}, memoised predictions) {wall_estimator} s. One DataLoader worker per job made the baseline "
    "step slower ({wall_other_train_baseline} s against {wall_train_baseline} s), so the jobs load their data "
    "in-process.\n\n"
    "*Convergence* (pilot curves, in-domain only). The two 4,000-step pilot runs (baseline and ros_dcb, seed 0) "
    "were stopped by the end of a working session before they wrote their JSONs; their logs "
    "(`benchmarks/results/pilot/logs/`) are what remains: the baseline was at 4.780 px in-domain after 2,000 "
    "steps (ros_dcb: 4.885 px), its training loss still fell 9 % between steps 1,200 and 2,000 (19.41 to 17.65; "
    "ros_dcb 10.44 to 9.80). The issue's rule (<= 1.0 px and < 5 % over the last 30 %) is out of reach of this "
    "budget: 2,000 steps, more than three times what a training cell gets here, leave the error near 5 px. "
    "**So no comparison in this grid counts by the issue's rule**; all are reported anyway, flagged.\n\n"
    "*Choice.* With the rule out of reach the budget sets the step counts: the whole grid had to fit in what was "
    "left of one working session on the two cores (about 2 hours of wall time, two jobs at once). {cells} cells "
    "with {steps} steps per training cell, {estimator_steps} per estimator and {finetune_steps} per fine-tuning "
    "arm come to {cpu_hours} CPU-hours of steps by the pilot's CPU s/step, plus the evaluations and learning "
    "curves (roughly a tenth more); the pilot took about {pilot_cpu_hours} CPU-hours, within the issue's ~10. "
    "At {steps} steps the models are in their early, fast-learning phase (the demo's 360-step model is at "
    "about half the best constant guess's error in-domain): the grid compares how fast each objective teaches "
    "a model in its first {steps} steps, not where it converges; every cell's own convergence check is "
    "reported. The fine-tuning arms get {finetune_steps} steps at a tenth of the training peak learning rate, "
    "as examples/dape.py (neither tuned). IGEV-Stereo is left out: a second family's training cells (it would "
    "also start from random weights here) would about double the training budget."
)
