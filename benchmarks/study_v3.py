"""Evidence v3 (issue 19): the pre-registered study (benchmarks/results/v3/PLAN.md).

    python benchmarks/study_v3.py run [--scratch DIR]   # walk the runs in order; resumable
    python benchmarks/study_v3.py list                  # done / partial (step) / pending
    python benchmarks/study_v3.py sync DEST_CHECKOUT    # copy finished runs into a checkout
    python benchmarks/study_v3.py report                # REPORT.md from the result JSONs
    python benchmarks/study_v3.py tails                 # exploratory: where the final models' errors lie

Run it as a path script from a frozen worktree with its own (non-editable) install, one
thread on one core (NOTES.md, "Evidence v3"):

    OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python benchmarks/study_v3.py run --scratch /work/v3-run/runs

A finished run (its ``result.json`` exists) is skipped; a partial one resumes from its
latest checkpoint in the scratch folder (every 200 steps) with the same numbers as an
uninterrupted run. ``--design tiny`` is a seconds-long miniature (smoke tests; write it to a
throwaway ``--results`` folder).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if not __package__:  # run as a path: make "benchmarks" importable, after site-packages
    sys.path.append(str(Path(__file__).resolve().parents[1]))

from benchmarks.v3 import report as _report  # noqa: E402
from benchmarks.v3 import runs as _runs  # noqa: E402
from benchmarks.v3 import tails as _tails  # noqa: E402
from benchmarks.v3.design import FULL, TINY  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", choices=("run", "list", "sync", "report", "tails"))
    p.add_argument("dest", nargs="?", help="sync: the checkout (or its benchmarks/results/v3 folder) to copy into")
    p.add_argument("--results", type=Path, default=_runs.RESULTS, help="results root (default benchmarks/results/v3)")
    p.add_argument("--scratch", type=Path, default=_runs.ROOT / "runs" / "v3",
                   help="checkpoints and label folders, outside git (default runs/v3)")
    p.add_argument("--design", choices=("full", "tiny"), default="full")
    p.add_argument("--max-runs", type=int, default=None, help="stop after this many runs")
    args = p.parse_args(argv)
    d = FULL if args.design == "full" else TINY
    if args.command == "run":
        _runs.study(d, args.results, args.scratch, max_runs=args.max_runs)
    elif args.command == "list":
        rows = _runs.status(d, args.results, args.scratch)
        for row in rows:
            print(f"{row['state']:<20s} {row['run']}")
        done = sum(r["state"] == "done" for r in rows)
        print(f"{done} of {len(rows)} known runs done; {_runs.spent_cpu_seconds(args.results) / 3600:.2f} CPU-hours "
              f"spent (main and secondary runs are listed once the selection exists)")
    elif args.command == "sync":
        if not args.dest:
            p.error("sync needs DEST (a checkout)")
        dest = Path(args.dest)
        dest = dest if dest.name == "v3" else dest / "benchmarks" / "results" / "v3"
        written = _runs.sync(args.results, dest)
        print(f"{len(written)} file(s) written under {dest}")
    elif args.command == "tails":
        print(f"wrote {_tails.write(d, args.results)}")
    else:
        path = _report.write_report(d, args.results)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
