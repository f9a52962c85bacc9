"""Running the grid: one JSON per cell (written atomically; a cell whose JSON exists is
skipped, so the grid resumes), lock files so several workers share one results folder,
dependencies (a DAPE cell waits for the cells it needs), worker processes and a deadline.

A cell is claimed with ``<results>/.locks/<cell>.lock`` (holding the pid; stale locks of
dead processes are removed). A failed cell is reported and left pending; the others go on.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence

import numpy as np
import torch

from stepreg.data import atomic_write

from .grid import Cell, Settings, dependencies

PACKAGE = Path(__file__).resolve().parent
ROOT = PACKAGE.parents[1]
RESULTS = ROOT / "benchmarks" / "results"
QUICK_RESULTS = RESULTS / "quick"
WORK = ROOT / "runs" / "experiments-v2"
GRID_VERSION = 2


# --------------------------------------------------------------------------- environment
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


def command() -> str:
    """The command that started this run (the parent's, for a worker)."""
    if os.environ.get("STEPREG_EXPERIMENTS_COMMAND"):
        return os.environ["STEPREG_EXPERIMENTS_COMMAND"]
    threads = os.environ.get("OMP_NUM_THREADS")
    prefix = f"OMP_NUM_THREADS={threads} " if threads else ""
    module = sys.modules["__main__"].__spec__.name if getattr(sys.modules["__main__"], "__spec__", None) else None
    head = ["python", "-m", module.removesuffix(".__main__")] if module else ["python", sys.argv[0]]
    return prefix + " ".join([*head, *map(shlex.quote, sys.argv[1:])])


def write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (:func:`stepreg.data.atomic_write`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, text)


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=1, allow_nan=True) + "\n")


def load_results(results: Path) -> Dict[str, Dict[str, Any]]:
    """Every cell JSON of this grid version in ``results`` (the pilot's and older grids' are ignored)."""
    out = {}
    for path in sorted(results.glob("*.json")):
        with contextlib.suppress(OSError, ValueError):
            rec = json.loads(path.read_text())
            if isinstance(rec, dict) and "cell" in rec and rec.get("grid_version") == GRID_VERSION:
                out[rec["cell"]] = rec
    return out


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
def held(results: Path, name: str, poll: float = 5.0) -> Iterator[None]:
    """Hold lock ``name``, waiting while another live process holds it."""
    while not try_lock(results, name):
        time.sleep(poll)
    try:
        yield
    finally:
        unlock(results, name)


# --------------------------------------------------------------------------- cells
def result_path(results: Path, cell: Cell) -> Path:
    return results / f"{cell.id}.json"


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (DataLoader workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run_cell(cell: Cell, s: Settings, results: Path, body: Callable[[Cell], Dict[str, Any]]) -> Dict[str, Any]:
    """Run one cell (``body(cell)`` returns its results) and write its JSON atomically."""
    t0, c0 = time.perf_counter(), cpu_seconds()
    started = utc_now()
    print(f"cell {cell.id} ({s.name} grid) started {started}", flush=True)
    out = body(cell)
    flag = "--quick " if s.name == "quick" else ""
    record = {
        "cell": cell.id, "grid_version": GRID_VERSION, **dataclasses.asdict(cell), "grid": s.name,
        "settings": dataclasses.asdict(s), "started_utc": started, "finished_utc": utc_now(),
        "wall_seconds": time.perf_counter() - t0, "cpu_seconds": cpu_seconds() - c0, "machine": machine(),
        "command": command(), "reproduce": f"OMP_NUM_THREADS=1 python -m benchmarks.experiments {flag}--cell {cell.id}",
        **out,
    }
    write_json(result_path(results, cell), record)
    print(f"cell {cell.id} done in {record['wall_seconds']:.0f} s", flush=True)
    return record


def blocked(s: Settings, cell: Cell, results: Path) -> bool:
    """A cell waits until every cell it needs has its JSON."""
    return any(not result_path(results, d).exists() for d in dependencies(s, cell))


def work_loop(cells: Sequence[Cell], s: Settings, results: Path, body: Callable[[Cell], Dict[str, Any]], *,
              deadline: Optional[float] = None, after_cell: Optional[Callable[[], None]] = None,
              poll: float = 10.0) -> int:
    """Run every pending cell (skipping those with a JSON, claimed by another process or
    waiting for a dependency that is not in ``cells`` nor running); returns how many ran here."""
    ran = 0
    failed: set = set()
    ids = {c.id for c in cells}
    while True:
        if deadline is not None and time.time() >= deadline:
            print("deadline reached: no new cell started", flush=True)
            return ran
        pending = [c for c in cells if not result_path(results, c).exists() and c.id not in failed]
        if not pending:
            return ran
        claimed, waiting = None, False
        for c in pending:
            if blocked(s, c, results):
                deps = [d for d in dependencies(s, c) if not result_path(results, d).exists()]
                # worth waiting for only if someone will produce it
                if any((d.id in ids and d.id not in failed) or lock_holder(results, d.id) is not None for d in deps):
                    waiting = True
                continue
            if try_lock(results, c.id):
                if result_path(results, c).exists():  # finished meanwhile
                    unlock(results, c.id)
                    continue
                claimed = c
                break
        if claimed is None:
            if waiting:
                time.sleep(poll)
                continue
            return ran  # everything left runs elsewhere or cannot run
        try:
            run_cell(claimed, s, results, body)
            ran += 1
        except Exception:  # report it, leave the cell pending, go on with the others
            traceback.print_exc()
            print(f"cell {claimed.id} FAILED (left pending)", file=sys.stderr, flush=True)
            failed.add(claimed.id)
        finally:
            unlock(results, claimed.id)
        if after_cell is not None:
            try:
                after_cell()
            except Exception:  # a report bug must not stop the grid
                traceback.print_exc()


def parse_deadline(text: Optional[str]) -> Optional[float]:
    """``HH:MM`` (UTC, the next such time) -> a timestamp."""
    if not text:
        return None
    now = _dt.datetime.now(_dt.timezone.utc)
    hh, mm = (int(x) for x in text.split(":"))
    when = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
    if when < now - _dt.timedelta(hours=12):
        when += _dt.timedelta(days=1)
    return when.timestamp()


def default_jobs(threads: int = 1) -> int:
    """Workers that fit the CPUs this process may run on (its affinity mask), ``threads`` each."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, cpus // max(1, threads))


def launcher(script: str = "") -> List[str]:
    """How to start this program again the way it was started: ``python -m benchmarks.experiments[.script]``
    or, when it runs as a path (the frozen worktree's way, see ``__main__``), ``python <path>``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name.startswith("benchmarks."):
        return [sys.executable, "-m", "benchmarks.experiments" + (f".{script}" if script else "")]
    return [sys.executable, str(PACKAGE / f"{script}.py" if script else PACKAGE)]


def child_env(threads: int = 1) -> Dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1",
            "STEPREG_EXPERIMENTS_COMMAND": command()}


def spawn_workers(jobs: int, argv: List[str], threads: int = 1) -> List[int]:
    """Start ``jobs`` worker processes of this program (``argv`` + ``--worker``), wait, return their codes."""
    env = child_env(threads)
    procs = []
    for _ in range(jobs):
        procs.append(subprocess.Popen([*launcher(), *argv, "--worker"], cwd=ROOT, env=env))
        time.sleep(2.0)  # let the first worker claim its cell
    return [p.wait() for p in procs]


def sync(src: Path, dst: Path) -> List[Path]:
    """Copy the cell JSONs (and the pilot's) of ``src`` that ``dst`` lacks or holds in another
    version, atomically; returns the files written. Lets a checkout collect what a grid running
    elsewhere (a frozen worktree) has finished."""
    written = []
    for path in sorted(src.glob("*.json")) + sorted((src / "pilot").glob("*.json")):
        target = dst / path.relative_to(src)
        data = path.read_bytes()
        if not target.exists() or target.read_bytes() != data:
            write_text(target, data.decode("utf-8"))
            written.append(target)
    return written

