"""The pilot: what the step counts were chosen from (in-domain numbers only).

    python -m benchmarks.experiments --pilot timing                     # s/step of every cell type, two jobs at once
    python -m benchmarks.experiments --pilot curves --pilot-workers W   # baseline and ros_dcb, 4000 steps

* ``timing``: each cell type (training with baseline, ros_dcb and the SRU, a DAPE
  fine-tuning arm, the estimator pre-training) runs 30 steps in two processes at once
  (the grid runs two jobs on the 2 cores); the baseline also with one DataLoader worker
  per job; median wall and CPU seconds per step after 5 warm-up steps.
* ``curves``: the learning curve of the baseline and ros_dcb (seed 0) over a long run,
  in-domain held-out EPE every 250 steps on the 32 in-domain evaluation scenes. No
  cross-domain set is evaluated.

Results: ``benchmarks/results/pilot/*.json`` (committed); the report's settings
section reads them.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

if not __package__:  # run as a path (see __main__): make "benchmarks" importable, after site-packages
    sys.path.append(str(Path(__file__).resolve().parents[2]))

import torch  # noqa: E402

from stepreg import engine  # noqa: E402
from stepreg.dape import EdgeEstimator  # noqa: E402

from benchmarks.experiments.cells import (FrozenPredictions, estimator_train_set, eval_sets,  # noqa: E402
                                          source_train_set, target_scenes, train, write_oracle_labels)
from benchmarks.experiments.grid import FULL, Settings  # noqa: E402
from benchmarks.experiments.scheduler import ROOT, child_env, command, launcher, machine, utc_now, write_json  # noqa: E402

PILOT = ROOT / "benchmarks" / "results" / "pilot"
TIMING_KINDS = ("train_baseline", "train_ros", "train_ros_dcb", "train_sru", "finetune_sparse", "finetune_edge",
                "estimator")
# (cell type, DataLoader workers) measured: ros costs what ros_dcb does and a sparse-only arm what an edge arm
# does (the same forward and backward; the report falls back on them), so they are left out to keep the pilot short.
TIMING_RUNS = (("train_baseline", 0), ("train_baseline", 1), ("train_ros_dcb", 0), ("train_sru", 0),
               ("finetune_edge", 0), ("estimator", 0))
CURVE_OBJECTIVES = ("baseline", "ros_dcb")
CURVE_STEPS, CURVE_EVERY = 4000, 250


def time_one(kind: str, workers: int, steps: int, s: Settings = FULL) -> Dict[str, Any]:
    """Seconds per step of one cell type (random weights: the cost does not depend on them)."""
    s = dataclasses.replace(s, num_workers=workers)
    engine.seed_everything(0)
    objective = kind[len("train_"):] if kind.startswith("train_") else s.dape_objective
    model, obj = engine.prepare_model(s.model, s.preset, objective)
    kwargs: Dict[str, Any] = {}
    batch = s.batch_size
    if kind == "estimator":  # the steady state: every prediction already computed once
        estimator = EdgeEstimator()
        module = FrozenPredictions(model.eval(), estimator, s.train_iters)
        data = estimator_train_set(dataclasses.replace(s, estimator_scenes=s.estimator_batch), 0)
        kwargs = dict(params=list(estimator.parameters()), use_edges=False)
        batch = s.estimator_batch
        config = dataclasses.replace(obj.config, low_res=False)
    else:
        module = engine.TrainingModule(model, config=obj.config)
        module.train()
        engine.freeze_bn(module)
        config = obj.config
        if kind.startswith("finetune"):
            labels = write_oracle_labels(target_scenes(s, 0), Path(tempfile.mkdtemp()) / "labels")
            data = engine.TrainingSet(target_scenes(s, 0), seed=0, edge_root=labels, sparsify="fixed",
                                      sparsify_t=s.sparsify_t, sparsify_keep=s.sparsify_keep)
            config = dataclasses.replace(config, low_res=False)
            kwargs = dict(use_edges=kind == "finetune_edge", edge_t=0.25)
        else:
            data = source_train_set(s, 0)
    hist = train(module, data, s=s, config=config, steps=steps, lr=s.lr, seed=0, batch_size=batch,
                 label=f"timing {kind} workers={workers}", **kwargs)
    return {"kind": kind, "workers": workers, "steps": steps, "batch_size": batch,
            "median_seconds_per_step": hist["median_seconds_per_step"], "mean_seconds_per_step": hist["seconds_per_step"],
            "median_cpu_seconds_per_step": hist["median_cpu_seconds_per_step"],
            "note": "estimator: one fixed batch of scenes, so every step after the first reads memoised predictions"
            if kind == "estimator" else ""}


def _spawn(args: List[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([*launcher("pilot"), *args], cwd=ROOT, env=child_env(1), stdout=log.open("w"),
                            stderr=subprocess.STDOUT)


def timing(steps: int = 30) -> Path:
    """The cell types of ``TIMING_RUNS``, two identical jobs at once each."""
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="pilot-timing-"))
    load = [os.getloadavg()]
    for kind, workers in TIMING_RUNS:
        outs = [tmp / f"{kind}-{workers}-{j}.json" for j in range(2)]
        procs = [_spawn(["--time-one", kind, "--workers", str(workers), "--steps", str(steps), "--out", str(o)],
                        o.with_suffix(".log")) for o in outs]
        codes = [p.wait() for p in procs]
        if any(codes):
            raise RuntimeError(f"timing {kind} workers={workers} failed: see {tmp}")
        pair = [json.loads(o.read_text()) for o in outs]
        row = {"kind": kind, "workers": workers, "batch_size": pair[0]["batch_size"], "steps": steps,
               "median_seconds_per_step": [p["median_seconds_per_step"] for p in pair],
               "mean_seconds_per_step": [p["mean_seconds_per_step"] for p in pair],
               "median_cpu_seconds_per_step": [p["median_cpu_seconds_per_step"] for p in pair]}
        rows.append(row)
        load.append(os.getloadavg())
        print(row, flush=True)
    path = PILOT / "timing.json"
    write_json(path, {"what": "seconds per training step, two identical jobs side by side (one torch thread each)",
                      "measured_utc": utc_now(), "command": command(), "machine": machine(), "rows": rows,
                      "loadavg": load, "settings": dataclasses.asdict(FULL)})
    return path


def curve_one(objective: str, steps: int, every: int, workers: int, seed: int = 0) -> Dict[str, Any]:
    """One long run: in-domain held-out EPE (and ratio, >3px) every ``every`` steps."""
    s = dataclasses.replace(FULL, num_workers=workers)
    engine.seed_everything(seed)
    model, obj = engine.prepare_model(s.model, s.preset, objective)
    module = engine.TrainingModule(model, config=obj.config)
    module.train()
    engine.freeze_bn(module)
    source = eval_sets(s)["source"]

    def curve() -> Dict[str, float]:
        m = engine.evaluate(model, source, iters=s.valid_iters).metrics
        return {"epe": m["px/epe"], "ratio": m["ratio"], "bad3": m["px/bad3"]}

    hist = train(module, source_train_set(s, seed), s=s, config=obj.config, steps=steps, lr=s.lr, seed=seed,
                 curve=curve, curve_points=steps // every, label=f"pilot {objective}")
    return {"objective": objective, "seed": seed, "steps": steps, "every": every, "workers": workers,
            "what": "in-domain held-out EPE (32 scenes, split val, seed 0), 16 updates", "history": hist,
            "measured_utc": utc_now(), "command": command(), "machine": machine(),
            "settings": dataclasses.asdict(s)}


def curves(workers: int) -> List[Path]:
    tmp = PILOT / "logs"
    tmp.mkdir(parents=True, exist_ok=True)
    outs = [PILOT / f"curve__{o}__seed0.json" for o in CURVE_OBJECTIVES]
    procs = [_spawn(["--curve-one", o, "--workers", str(workers), "--out", str(out)], tmp / f"curve__{o}.log")
             for o, out in zip(CURVE_OBJECTIVES, outs)]
    if any(p.wait() for p in procs):
        raise RuntimeError(f"a pilot curve failed: see {tmp}")
    return outs


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description="One job of the pilot (started by timing() / curves()).")
    p.add_argument("--time-one", choices=TIMING_KINDS)
    p.add_argument("--curve-one", choices=CURVE_OBJECTIVES)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--steps", type=int, default=CURVE_STEPS)
    p.add_argument("--every", type=int, default=CURVE_EVERY)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.time_one:
        result = time_one(args.time_one, args.workers, args.steps)
    else:
        t0 = time.perf_counter()
        result = curve_one(args.curve_one, args.steps, args.every, args.workers)
        result["wall_seconds"] = time.perf_counter() - t0
    write_json(Path(args.out), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
