"""The pilot the grid's step counts were chosen from, as the report reads it: its step-cost
timing and learning-curve JSONs (and the logs of curve runs stopped before they wrote one),
the CPU-hours it and the grid take, and the report's pilot section with the step choice."""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from . import plots
from .grid import STEP_CHOICE, Settings, grid
from .scheduler import RESULTS
from .tables import table

PILOT = RESULTS / "pilot"
CURVE_ORDER = ("baseline", "ros_dcb")


def load_pilot(folder: Path = PILOT) -> Dict[str, Any]:
    out: Dict[str, Any] = {"curves": {}}
    if (folder / "timing.json").is_file():
        out["timing"] = json.loads((folder / "timing.json").read_text())
    for path in sorted(folder.glob("curve__*.json")):
        rec = json.loads(path.read_text())
        out["curves"][rec["objective"]] = rec
    # Logs of curve runs that never wrote their JSON (stopped early): what they printed is kept.
    out["logs"] = {path.stem[len("curve__"):]: path.read_text() for path in sorted((folder / "logs").glob("curve__*.log"))
                   if path.stem[len("curve__"):] not in out["curves"]}
    return out


_LOG_STEP = re.compile(r"step\s+(\d+)/\d+ .*?\| ([0-9.]+) s/step")


def logged_seconds(log: str) -> float:
    """Training seconds a curve run's log accounts for: each printed interval's steps x its s/step."""
    total, prev = 0.0, 0
    for m in _LOG_STEP.finditer(log):
        step, sps = int(m.group(1)), float(m.group(2))
        total += (step - prev) * sps
        prev = step
    return total


def timing_by_kind(pilot: Dict[str, Any], workers: int) -> Dict[str, Dict[str, float]]:
    """Per cell type: mean over the two side-by-side jobs of the median wall and CPU s/step."""
    rows = pilot.get("timing", {}).get("rows", [])
    return {r["kind"]: {"wall": float(np.mean(r["median_seconds_per_step"])),
                        "cpu": float(np.mean(r["median_cpu_seconds_per_step"])), "batch": r["batch_size"]}
            for r in rows if r["workers"] == workers}


def curve_at(curve: Sequence[Dict[str, Any]], step: int) -> Optional[Dict[str, Any]]:
    pts = [p for p in curve if p["step"] > 0]
    return min(pts, key=lambda p: abs(p["step"] - step)) if pts else None


def tail_improvement(curve: Sequence[Dict[str, Any]], end: int, tail: float = 0.3) -> Optional[float]:
    """Relative EPE drop of ``curve`` from ``(1 - tail) * end`` to ``end`` (curve points nearest)."""
    a, b = curve_at(curve, round((1 - tail) * end)), curve_at(curve, end)
    return None if a is None or b is None or a["epe"] <= 0 else (a["epe"] - b["epe"]) / a["epe"]


def pilot_numbers(pilot: Dict[str, Any], s: Settings) -> Dict[str, Any]:
    """The values the step-count choice quotes (see ``grid.STEP_CHOICE``)."""
    w = s.num_workers
    t = timing_by_kind(pilot, w)
    t_other = timing_by_kind(pilot, 1 - w) if w in (0, 1) else {}
    out: Dict[str, Any] = {"timing": t, "timing_other": t_other}
    for ob, rec in pilot.get("curves", {}).items():
        curve = rec["history"]["curve"]
        last = curve[-1]
        out[ob] = {"steps": rec["steps"], "final": last["epe"], "final_ratio": last.get("ratio"),
                   "best": min(p["epe"] for p in curve if p["step"] > 0),
                   "tail_full": tail_improvement(curve, rec["steps"]),
                   "at_grid": curve_at(curve, s.steps)["epe"] if curve_at(curve, s.steps) else None,
                   "tail_grid": tail_improvement(curve, s.steps)}
    return out


def pilot_cpu_hours(pilot: Dict[str, Any]) -> Optional[float]:
    """CPU-hours the pilot took: its long runs (one thread each) and its timing jobs (two per row)."""
    if not pilot.get("curves") and not pilot.get("logs"):
        return None
    hours = sum(rec["history"]["seconds"] for rec in pilot["curves"].values())
    hours += sum(logged_seconds(log) for log in pilot.get("logs", {}).values())
    for r in pilot.get("timing", {}).get("rows", []):
        hours += sum(r["mean_seconds_per_step"]) * r["steps"]
    return hours / 3600


def budget(s: Settings, pilot: Dict[str, Any]) -> Dict[str, float]:
    """CPU-hours the grid should take by the pilot's CPU s/step (training + DAPE; evaluation not included)."""
    t = timing_by_kind(pilot, s.num_workers)
    if not t:
        return {}
    cells = grid(s)
    hours = 0.0
    for c in cells:
        if c.kind == "train":  # ros costs what ros_dcb does (not timed separately)
            hours += s.steps * t.get(f"train_{c.objective}", t["train_ros_dcb"])["cpu"]
        elif c.estimator is not None:
            hours += s.estimator_steps * t["estimator"]["cpu"]
        else:  # a sparse-only arm costs what an edge arm does (not timed separately)
            hours += s.finetune_steps * t.get("finetune_sparse", t["finetune_edge"])["cpu"]
    return {"cells": len(cells), "cpu_hours": hours / 3600}


def pilot_section(s: Settings, plot_dir: Path, rel: str) -> List[str]:
    pilot = load_pilot()
    lines = ["### The pilot (in-domain only) and the step counts", ""]
    if "timing" not in pilot and not pilot["curves"] and not pilot["logs"]:
        return lines + ["(the pilot has not run)", ""]
    if "timing" in pilot:
        tm = pilot["timing"]
        rows = []
        for r in tm["rows"]:
            rows.append([r["kind"], r["workers"], r["batch_size"],
                         " / ".join(f"{x:.3f}" for x in r["median_seconds_per_step"]),
                         " / ".join(f"{x:.3f}" for x in r["median_cpu_seconds_per_step"])])
        lines += [f"Step cost ({tm['measured_utc']}, `{tm['command']}`): each cell type ran {tm['rows'][0]['steps']} "
                  "steps in two processes at once; median seconds per step after 5 warm-up steps, wall and CPU "
                  "of the training process (a DataLoader worker's CPU is not in the CPU column), each job / the "
                  "other. `estimator`: DAPE's estimator pre-training on memoised predictions of the frozen model.",
                  "", table(["cell type", "DataLoader workers", "batch", "wall s/step (job 1 / job 2)",
                             "CPU s/step (job 1 / job 2)"], rows), ""]
    if pilot["curves"]:
        steps = sorted({p["step"] for rec in pilot["curves"].values() for p in rec["history"]["curve"]})
        rows = []
        for st in steps:
            row = [st]
            for ob in CURVE_ORDER:
                rec = pilot["curves"].get(ob)
                p = next((q for q in rec["history"]["curve"] if q["step"] == st), None) if rec else None
                row += ["-" if p is None else f"{p['epe']:.3f}", "-" if p is None else f"{p['ratio']:.3f}"]
            rows.append(row)
        head = ["step"] + [f"{ob} {x}" for ob in CURVE_ORDER for x in ("EPE", "ratio")]
        any_rec = next(iter(pilot["curves"].values()))
        lines += [f"Learning curves of the long pilot runs (seed 0, {any_rec['steps']} steps, the recipe above, "
                  f"OneCycleLR over {any_rec['steps']} + {s.extra_steps} steps; in-domain EPE on the "
                  f"{s.eval_samples} in-domain evaluation scenes; `{any_rec['command']}`):", "",
                  table(head, rows), ""]
        name = "pilot_curves.png"
        series = {ob: ([p["step"] for p in rec["history"]["curve"] if p["step"] > 0],
                       [p["epe"] for p in rec["history"]["curve"] if p["step"] > 0])
                  for ob, rec in pilot["curves"].items()}
        plots.line_plot(plot_dir / name, series, "pilot: in-domain EPE during a long run (seed 0)", "step",
                        "EPE (px, log)", log_y=True)
        lines += [f"![pilot learning curves]({rel}/{name})", ""]
    for ob, log in pilot["logs"].items():
        lines += [f"Log of the pilot's `{ob}` curve run (stopped before it wrote its JSON; "
                  f"`benchmarks/results/pilot/logs/curve__{ob}.log`):", "", "```", log.rstrip(), "```", ""]
    lines += ["**The choice** (written before any cell's cross-domain number existed; the figures in it are "
              "computed from the pilot's JSONs):", "", STEP_CHOICE.format(**choice_values(s, pilot)), ""]
    return lines


def choice_values(s: Settings, pilot: Dict[str, Any]) -> Dict[str, Any]:
    """The named values ``grid.STEP_CHOICE`` quotes, computed from the pilot's JSONs."""
    n = pilot_numbers(pilot, s)
    t = n["timing"]
    b = budget(s, pilot)
    fmt = lambda x, d=3: "n/a" if x is None else f"{x:.{d}f}"  # noqa: E731
    pct = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
    out = {"steps": s.steps, "finetune_steps": s.finetune_steps, "estimator_steps": s.estimator_steps,
           "estimator_batch": s.estimator_batch, "workers": s.num_workers, "cells": b.get("cells", "n/a"),
           "cpu_hours": fmt(b.get("cpu_hours"), 1), "pilot_cpu_hours": fmt(pilot_cpu_hours(pilot), 1)}
    for kind, v in t.items():
        out[f"cpu_{kind}"], out[f"wall_{kind}"] = fmt(v["cpu"]), fmt(v["wall"])
    for kind, v in n["timing_other"].items():
        out[f"wall_other_{kind}"] = fmt(v["wall"])
    base_steps = n.get("baseline", {}).get("steps")
    out["pilot_over_grid"] = "n/a" if not base_steps else f"{base_steps / s.steps:.1f}"
    for ob in CURVE_ORDER:
        v = n.get(ob, {})
        out[f"{ob}_pilot_steps"] = v.get("steps", "n/a")
        out[f"{ob}_final"] = fmt(v.get("final"))
        out[f"{ob}_best"] = fmt(v.get("best"))
        out[f"{ob}_tail_full"] = pct(v.get("tail_full"))
        out[f"{ob}_at_grid"] = fmt(v.get("at_grid"))
        out[f"{ob}_tail_grid"] = pct(v.get("tail_grid"))
    return out
