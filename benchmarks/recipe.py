"""CPU training recipe probe for the tiny presets, and the evaluation protocol for real pairs.

    python benchmarks/recipe.py --steps 600 --lr 1e-3 --batch-size 4 --out runs/recipe/a
    python benchmarks/recipe.py --generator            # items/s of the synthetic domains
    python benchmarks/recipe.py --timing               # seconds per training step of a few settings
    python benchmarks/recipe.py --checkpoint runs/demo/checkpoint.pt --real motorcycle   # ratios, real pairs
    python benchmarks/recipe.py --summary runs/recipe/*   # Markdown table of runs over seeds, by setting

Trains with the public :mod:`stepreg.engine` API exactly as ``examples/train.py``
does (AdamW + OneCycleLR over ``--steps``, gradient clipping 1.0, frozen
BatchNorm, :class:`~stepreg.engine.TrainingSet` + :class:`~stepreg.engine.StepBatchSampler`)
and evaluates at a few points of the run: held-out source-domain scenes
("in-domain"), the photo-validation domain (held-out photos) and the target
domain, each as EPE and as the ratio EPE / best-constant EPE. Training wall
time excludes evaluation, so curves of different settings compare at equal
training time. One JSON line per evaluation goes to ``OUT/log.jsonl``.

Best constant guess (per dataset): ``mean |gt - median(gt)|`` over the pixels
:mod:`stepreg.metrics` counts (valid, finite, > 0) of the dataset pooled (one
median for the whole dataset; :func:`stepreg.engine.evaluate`'s ``const/epe``).

Evaluation protocol for real pairs (fixed before any real-pair number was
looked at; a general rule, the same for every real pair):

1. Resize both views to width ``Ws`` = the width of the virtual scenes the
   model was trained on (``SyntheticStereo.scene_width``: 2 x the training
   crop width for ``source_domain``, e.g. 256 for 64x128 crops), keeping the
   aspect ratio (height rounded to the nearest pixel), with antialiased
   bilinear resampling (``F.interpolate(mode="bilinear", antialias=True)``),
   up or down.  Reason: the synthetic disparities, object sizes and texture
   scales are drawn in units of the scene width (disparity as a fraction of
   the width is what a camera's field of view and baseline fix), so at width
   ``Ws`` a real pair's statistics in pixels are those of training.  Nothing
   about the pair but its width is used.
2. Predict with :func:`stepreg.engine.predict` (``--valid-iters``
   updates: the demo uses 16, chosen on the photo-validation domain, where 8-16
   beat 32 for models trained with 8; padded to the model's multiple),
   upsample the disparity bilinearly to the native size and multiply it by
   ``W / Ws``.
3. EPE over the pair's valid native-resolution pixels (in native pixels);
   ratio = EPE / (mean |gt - median(gt)| over the same pixels).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

if not __package__:  # run as a path: make "benchmarks" importable, after site-packages
    sys.path.append(str(Path(__file__).resolve().parents[1]))

from benchmarks.experiments.tables import stats, table  # noqa: E402
from stepreg import engine as T  # noqa: E402
from stepreg.adapters import model_names  # noqa: E402
from stepreg.data import SyntheticStereo, motorcycle  # noqa: E402
from stepreg.engine import load_model  # noqa: E402
from stepreg.engine.objectives import OBJECTIVES  # noqa: E402


# --------------------------------------------------------------------------- metrics
def evaluate_ratio(model, dataset, *, iters: int, num: int, width: Optional[int] = None) -> Dict[str, float]:
    """EPE (px, pixel-weighted), best-constant EPE and their ratio over the first ``num`` items
    (:func:`stepreg.engine.evaluate`: the counted pixels of :mod:`stepreg.metrics`, one median
    for all of them; ``width``: the model sees each pair at that width, metrics at native size)."""
    m = T.evaluate(model, dataset, iters=iters, max_samples=num, edge_threshold=None, width=width).metrics
    return {"epe": m["px/epe"], "const": m["const/epe"], "ratio": m["ratio"]}


def evaluate_real_pair(model, sample: Mapping[str, torch.Tensor], *, scene_width: float,
                       iters: int = 32) -> Dict[str, float]:
    """The real-pair protocol of the module docstring: ``{"epe", "const", "ratio", "width"}``."""
    ws = int(round(scene_width))
    return {**evaluate_ratio(model, [sample], iters=iters, num=1, width=ws), "width": ws}


# --------------------------------------------------------------------------- data
def eval_sets(size: Sequence[int], scene_width: Optional[float], num: int,
              overrides: Optional[Mapping[str, object]] = None) -> Dict[str, torch.utils.data.Dataset]:
    """Held-out (split "val") in-domain, photo-validation and target scenes at ``size``
    (``overrides`` of the source parameters apply to the first two)."""
    kw = {} if scene_width is None else {"scene_width": scene_width}
    src = dict(kw, **(overrides or {}))
    return {key: T.build_dataset(name, split="val", size=size, num_samples=num, seed=0, overrides=params)
            for key, name, params in (("in_domain", "synthetic", src), ("photo_val", "synthetic_val", src),
                                      ("target", "synthetic_target", kw))}


def train_set(args) -> T.TrainingSet:
    kw = {} if args.scene_width is None else {"scene_width": args.scene_width}
    base = T.build_dataset("synthetic", size=args.crop, num_samples=args.samples, seed=args.seed,
                           overrides={**kw, **overrides(args)})
    aug = T.build_augmentor(args.crop, sparse=False) if args.augment == "on" else None
    return T.TrainingSet(base, augmentor=aug, seed=args.seed)


def overrides(args) -> Dict[str, object]:
    """``--set KEY=JSON`` pairs: overrides of the source-domain parameters."""
    out = {}
    for item in args.set or []:
        key, _, value = item.partition("=")
        out[key] = json.loads(value)
    return out


# --------------------------------------------------------------------------- runs
def run(args) -> int:
    """One training run through :func:`stepreg.engine.fit` (skipping non-finite steps),
    evaluated at the ``--eval-at`` fractions of it."""
    torch.set_num_threads(args.threads)
    T.seed_everything(args.seed)
    model, objective = T.prepare_model(args.model, args.config, args.objective)
    module = T.TrainingModule(model)
    cfg = T.TrainConfig(objective.config, args.steps, args.batch_size, args.train_iters, lr=args.lr,
                        warmup=args.warmup, extra_steps=args.extra_steps, skip_nonfinite=True, seed=args.seed,
                        num_workers=args.num_workers)
    data = train_set(args)
    sets = eval_sets(args.eval_size or args.crop, args.scene_width, args.eval_samples, overrides(args))
    scene_width = sets["in_domain"].scene_width
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    T.write_json(out / "args.json", vars(args))  # the run's settings, beside its log
    log = T.AppendLog(out / "log.jsonl", mode="w")
    marks = sorted({max(1, int(round(args.steps * f))) for f in args.eval_at})
    model.train()
    T.freeze_bn(model)
    clock = {"train": 0.0, "t0": time.perf_counter()}
    losses: List[float] = []
    print(f"{args.model}/{args.config} {args.objective} lr {args.lr} warmup {args.warmup} batch {args.batch_size} crop {args.crop} "
          f"iters {args.train_iters} threads {args.threads} workers {args.num_workers} augment {args.augment} "
          f"scene width {scene_width:g} steps {args.steps} overrides {overrides(args)}", flush=True)

    def at_marks(step: int, res: T.StepResult) -> None:
        losses.append(res.parts["total"])
        if step not in marks:
            return
        clock["train"] += time.perf_counter() - clock["t0"]
        train_time = clock["train"]
        rec = {"step": step, "train_s": round(train_time, 1), "s_per_step": round(train_time / step, 4),
               "loss": float(np.mean(losses[-50:]))}
        for name, ds in sets.items():
            rec[name] = evaluate_ratio(model, ds, iters=args.valid_iters, num=args.eval_samples)
        log.write(rec)
        print(f"step {step:5d} | {train_time:6.1f} s | loss {rec['loss']:.3f} | " + " | ".join(
            f"{k} {rec[k]['epe']:.2f} px ({rec[k]['ratio']:.3f})" for k in sets), flush=True)
        clock["t0"] = time.perf_counter()

    T.fit(module, data, cfg, hooks=[at_marks])
    if args.save:
        T.save_checkpoint(out / "model.pt", model=model.state_dict(), config={
            "model": args.model, "config": args.config, "objective": args.objective, "crop": list(args.crop),
            "scene_width": scene_width})
    log.close()
    return 0


def timing(args) -> int:
    """Seconds per training step (median of 6 after 2 warm-up steps) of a few settings."""
    torch.set_num_threads(args.threads)
    for batch, crop, iters in [(2, (64, 128), 8), (4, (64, 128), 8), (8, (64, 128), 8), (2, (64, 128), 4),
                               (2, (64, 128), 12), (2, (96, 192), 8), (2, (128, 256), 8), (1, (128, 256), 8)]:
        model, objective = T.prepare_model(args.model, args.config, args.objective)
        module = T.TrainingModule(model)
        cfg = T.TrainConfig(objective.config, steps=100, batch_size=batch, iters=iters, lr=1e-4)
        optimizer, scheduler = T.build_optimizer(module.parameters(), cfg.lr, cfg.steps)
        scaler = T.make_scaler("cpu", "off")
        ds = SyntheticStereo.source_domain(batch, size=crop)
        b = {k: torch.stack([ds[i][k] for i in range(batch)]) for k in ("left", "right", "disp", "valid")}
        model.train()
        T.freeze_bn(model)
        times = []
        for k in range(8):
            t = time.perf_counter()
            T.train_step(module, b, cfg, optimizer=optimizer, scheduler=scheduler, scaler=scaler)
            times.append(time.perf_counter() - t)
        s = float(np.median(times[2:]))
        print(f"batch {batch} crop {crop[0]}x{crop[1]} iters {iters:2d} threads {args.threads}: {s:.3f} s/step, "
              f"{batch * crop[0] * crop[1] / s / 1e3:.1f} kpx/s", flush=True)
    return 0


def generator(args) -> int:
    """Items per second of each synthetic domain, one process (single thread)."""
    torch.set_num_threads(1)
    for name in ("source_domain", "validation_domain", "target_domain"):
        for size in ((64, 128), (128, 256)):
            ds = getattr(SyntheticStereo, name)(64, size=size)
            ds[0]  # photos loaded once per process
            t = time.perf_counter()
            for i in range(1, 33):
                ds[i]
            per = (time.perf_counter() - t) / 32
            print(f"{name:18s} {size[0]}x{size[1]}: {per * 1e3:6.1f} ms/item, {1 / per:6.1f} items/s", flush=True)
    return 0


def evaluate_checkpoint(args) -> int:
    """Ratios of a checkpoint (``examples/train.py``'s or ``--save``'s) on the synthetic held-out
    sets and, with ``--real``, on real pairs by the protocol of the module docstring."""
    torch.set_num_threads(args.threads)
    loaded = load_model(args.checkpoint)
    crop = tuple(loaded.saved_config.get("crop") or args.crop)
    width = args.scene_width or loaded.saved_config.get("scene_width")
    sets = eval_sets(args.eval_size or crop, width, args.eval_samples)
    width = sets["in_domain"].scene_width if width is None else width
    results = {name: evaluate_ratio(loaded.model, ds, iters=args.valid_iters, num=args.eval_samples)
               for name, ds in sets.items()}
    if args.real:
        pairs = {"motorcycle": motorcycle}
        for name in args.real:
            results[name] = evaluate_real_pair(loaded.model, pairs[name](), scene_width=width, iters=args.valid_iters)
    print(f"{'dataset':12s} {'EPE px':>8s} {'const px':>9s} {'ratio':>7s}   ({args.valid_iters} updates; real pairs "
          f"at width {width:g})")
    for name, r in results.items():
        print(f"{name:12s} {r['epe']:8.3f} {r['const']:9.3f} {r['ratio']:7.3f}")
    if args.out_json:
        T.write_json(args.out_json, results)
    return 0


# Arguments that say where a run's output goes or what it prints, not what it trains.
_BOOKKEEPING = ("seed", "out", "save", "timing", "generator", "checkpoint", "real", "out_json", "summary", "sets",
                "reference", "eval_at")


def summarise(folders: Sequence[str], sets: Sequence[str] = ("in_domain", "photo_val"),
              reference: Optional[Tuple[str, str]] = None) -> str:
    """A Markdown table of runs grouped by setting (every ``args.json`` field but the seed and
    the bookkeeping): per seed the final in-domain ratio, then mean ± sample std over the seeds
    of each of ``sets``, and the seeds that failed (final in-domain ratio >= 1: no better than
    the best constant guess). Folders without both ``args.json`` and ``log.jsonl`` are skipped,
    and so are runs still going (last logged step short of their ``steps``), said in a last line.

    ``reference = (key, value)`` adds a table of paired differences: every group whose ``key``
    is not ``value`` against the group that differs from it in ``key`` alone, ratio of the
    group − ratio of the reference for each of ``sets``, paired by seed (the seeds both have),
    mean ± sample std."""
    runs, unfinished = [], []
    for folder in folders:
        path = Path(folder)
        if not ((path / "args.json").is_file() and (path / "log.jsonl").is_file()):
            continue
        args = json.loads((path / "args.json").read_text())
        lines = [json.loads(x) for x in (path / "log.jsonl").read_text().splitlines() if x.strip()]
        if lines and lines[-1]["step"] >= args.get("steps", 0):
            runs.append((args, lines[-1]))
        elif lines:
            unfinished.append(path.name)
    note = f"\n\nNot finished (left out): {', '.join(unfinished)}" if unfinished else ""
    if not runs:
        return "(no runs)" + note
    keys = sorted({k for a, _ in runs for k in a if k not in _BOOKKEEPING})
    varying = [k for k in keys if len({json.dumps(a.get(k)) for a, _ in runs}) > 1]
    groups: Dict[str, List] = {}
    settings: Dict[str, Dict[str, str]] = {}  # label -> the varying settings, as strings
    for a, last in runs:
        label = ", ".join(f"{k.replace('_', '-')} {a.get(k)}" for k in varying) or "all runs"
        groups.setdefault(label, []).append((a["seed"], last))
        settings[label] = {k: str(a.get(k)) for k in varying}
    head = ["setting", "steps", "in-domain ratio by seed"] + [f"{name} ratio, mean ± std" for name in sets] + ["failed"]
    rows = []
    for label, members in groups.items():
        members.sort(key=lambda x: x[0])
        cells = [label, str(members[0][1]["step"]),
                 " / ".join(f"{sd}: {last['in_domain']['ratio']:.3f}" for sd, last in members)]
        for name in sets:
            cells.append(_mean_std([last[name]["ratio"] for _, last in members]))
        failed = [str(sd) for sd, last in members if last["in_domain"]["ratio"] >= 1.0]
        cells.append(", ".join(failed) if failed else "none")
        rows.append(cells)
    text = table(head, rows)
    if reference is not None:
        text += "\n\n" + _paired(groups, settings, reference, sets)
    return text + note


def _mean_std(values: Sequence[float], sign: str = "") -> str:
    """``0.588 ± 0.052`` (sample std) over several values, the value alone for one."""
    mean, std, n = stats(values)
    return f"{mean:{sign}.3f} ± {std:.3f}" if n > 1 else f"{mean:{sign}.3f}"


def _paired(groups: Mapping[str, List], settings: Mapping[str, Dict[str, str]], reference: Tuple[str, str],
            sets: Sequence[str]) -> str:
    """The paired-difference table of :func:`summarise` (``reference = (key, value)``)."""
    key, value = reference
    by_settings = {tuple(sorted(v.items())): label for label, v in settings.items()}
    rows = []
    for label, members in groups.items():
        mine = settings[label]
        if key not in mine or mine[key] == value:
            continue
        ref_label = by_settings.get(tuple(sorted({**mine, key: value}.items())))
        if ref_label is None:
            continue
        ref = {sd: last for sd, last in groups[ref_label]}
        pairs = [(sd, last, ref[sd]) for sd, last in sorted(members, key=lambda x: x[0]) if sd in ref]
        if not pairs:
            continue
        cells = [f"{label} − {key.replace('_', '-')} {value}", ", ".join(str(sd) for sd, _, _ in pairs)]
        for name in sets:
            cells.append(_mean_std([a[name]["ratio"] - b[name]["ratio"] for _, a, b in pairs], sign="+"))
        rows.append(cells)
    head = ["paired difference (ratio)", "seeds"] + [f"Δ {name}" for name in sets]
    return table(head, rows) if rows else f"(no group has a {key} {value} twin)"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=model_names(), default="raft_stereo")
    p.add_argument("--config", default="tiny")
    p.add_argument("--objective", choices=tuple(OBJECTIVES), default="ros_dcb")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--lr", type=float, default=4e-4)
    p.add_argument("--extra-steps", type=int, default=100,
                   help="OneCycleLR over steps + this (upstream 100; 0 anneals to zero at the end)")
    p.add_argument("--warmup", type=float, default=0.01,
                   help="fraction of the schedule rising to the peak lr (OneCycleLR pct_start; upstream 0.01)")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--crop", type=int, nargs=2, default=[64, 128], metavar=("H", "W"))
    p.add_argument("--scene-width", type=float, default=None, help="virtual scene width (default 2 x crop width)")
    p.add_argument("--train-iters", type=int, default=8)
    p.add_argument("--valid-iters", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--augment", choices=("on", "off"), default="off")
    p.add_argument("--samples", type=int, default=100_000, help="training scenes (no repeats in a short run)")
    p.add_argument("--eval-samples", type=int, default=32)
    p.add_argument("--eval-size", type=int, nargs=2, default=None, help="synthetic evaluation size (default crop)")
    p.add_argument("--eval-at", type=float, nargs="+", default=[0.25, 0.5, 0.75, 1.0],
                   help="fractions of the run at which to evaluate")
    p.add_argument("--set", action="append", metavar="KEY=JSON",
                   help="override a source-domain parameter (training and in-domain / photo-validation sets)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/recipe/run")
    p.add_argument("--save", action="store_true", help="write OUT/model.pt at the end")
    p.add_argument("--timing", action="store_true", help="step-time table instead of a run")
    p.add_argument("--generator", action="store_true", help="generator cost instead of a run")
    p.add_argument("--checkpoint", default=None,
                   help="evaluate this checkpoint (examples/train.py's or --save's) instead of training")
    p.add_argument("--real", nargs="+", default=None, choices=("motorcycle",),
                   help="with --checkpoint: also these real pairs, by the protocol above")
    p.add_argument("--out-json", default=None, help="with --checkpoint: write the ratios here")
    p.add_argument("--summary", nargs="+", default=None, metavar="DIR",
                   help="print a Markdown table of these runs' final ratios, grouped by setting over seeds")
    p.add_argument("--sets", nargs="+", default=["in_domain", "photo_val"],
                   choices=("in_domain", "photo_val", "target"), help="with --summary: the sets in the table")
    p.add_argument("--reference", default=None, metavar="KEY=VALUE",
                   help="with --summary: also paired differences against the runs with KEY=VALUE "
                   "(e.g. objective=baseline), matched on every other setting and on the seed")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.summary:
        ref = None
        if args.reference:
            key, sep, value = args.reference.partition("=")
            if not sep or not key:
                print(f"error: --reference must be KEY=VALUE, got {args.reference!r}", file=sys.stderr)
                return 2
            ref = (key.replace("-", "_"), value)
        print(summarise(args.summary, args.sets, ref))
        return 0
    if args.generator:
        return generator(args)
    if args.timing:
        return timing(args)
    if args.checkpoint:
        return evaluate_checkpoint(args)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
