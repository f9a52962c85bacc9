"""Command line of the experiment grid (see the package docstring).

Two ways to start it:

* ``python -m benchmarks.experiments ...`` from the repository root (an editable install);
* ``python benchmarks/experiments ...`` (the package folder as a script) in a frozen
  worktree with a non-editable install: there ``-m`` from the root would import the
  worktree's ``stepreg/`` folder (which lacks ``stepreg.adapters``, installed from
  ``adapters/``) instead of the installed package; run as a path, the repository root is
  appended after site-packages, so the installed ``stepreg`` wins.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

if not __package__:  # run as a path: make "benchmarks" importable, after site-packages
    sys.path.append(str(Path(__file__).resolve().parents[2]))

import torch  # noqa: E402

from benchmarks.experiments import grid as G  # noqa: E402
from benchmarks.experiments import scheduler as S  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.experiments",
                                description="Experiments v2: SR-Stereo and DAPE on tiny models, CPU, resumable.")
    p.add_argument("--quick", action="store_true", help="the smoke grid (< 4 min; results in benchmarks/results/quick/)")
    p.add_argument("--only", nargs="+", choices=G.EXPERIMENTS, default=None, metavar="EXPERIMENT",
                   help=f"run only these experiments ({', '.join(G.EXPERIMENTS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="run only these seeds")
    p.add_argument("--cell", nargs="+", default=None, metavar="ID", help="run these cells (ids as --list prints)")
    p.add_argument("--list", action="store_true", help="print the grid (done / running / waiting / pending) and exit")
    p.add_argument("--report", action="store_true", help="regenerate EXPERIMENTS.md from the JSONs and exit")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: one per usable CPU)")
    p.add_argument("--deadline", default=None, metavar="HH:MM", help="start no new cell after this UTC time")
    p.add_argument("--results", default=None, help="results folder (default benchmarks/results[/quick])")
    p.add_argument("--work", default=None, help="checkpoints and labels (default runs/experiments-v2)")
    p.add_argument("--sync", default=None, metavar="DIR",
                   help="copy the finished cell JSONs of another results folder (a worktree's) here, then --report")
    p.add_argument("--pilot", choices=("timing", "curves"), default=None,
                   help="run a part of the pilot (in-domain only) instead of the grid")
    p.add_argument("--pilot-workers", type=int, default=0, help="DataLoader workers of the pilot's curve runs")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    if args.pilot:
        from benchmarks.experiments import pilot

        paths = [pilot.timing()] if args.pilot == "timing" else pilot.curves(args.pilot_workers)
        print("wrote " + ", ".join(map(str, paths)))
        return 0
    s = G.QUICK if args.quick else G.FULL
    results = Path(args.results) if args.results else (S.QUICK_RESULTS if args.quick else S.RESULTS)
    work = Path(args.work) if args.work else S.WORK
    from benchmarks.experiments import report

    if args.sync:
        copied = S.sync(Path(args.sync), results)
        print(f"copied {len(copied)} file(s) from {args.sync} to {results}")
    if args.report or args.sync:
        print(f"wrote {report.write_report(s, results)}")
        return 0
    try:
        cells = [G.Cell.parse(c) for c in args.cell] if args.cell else G.grid(s, args.only, args.seeds)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.list:
        for c in cells:
            state = ("done" if S.result_path(results, c).exists()
                     else "running" if S.lock_holder(results, c.id) is not None
                     else "waiting" if S.blocked(s, c, results) else "pending")
            print(f"{state:<8} {c.id}")
        done = sum(S.result_path(results, c).exists() for c in cells)
        print(f"{done} of {len(cells)} cells done ({s.name} grid, {results})")
        return 0
    jobs = S.default_jobs() if args.jobs is None else args.jobs
    if jobs < 1:
        print("error: --jobs must be >= 1", file=sys.stderr)
        return 2
    if jobs > 1 and not args.worker:
        codes = S.spawn_workers(jobs, argv)
        report.write_report(s, results)
        return max(codes)
    from benchmarks.experiments import cells as C

    t0 = time.perf_counter()
    ran = S.work_loop(cells, s, results, lambda c: C.run(c, s, results, work), deadline=S.parse_deadline(args.deadline),
                      after_cell=lambda: report.write_report(s, results))
    report.write_report(s, results)
    print(f"{ran} cell(s) run here in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
