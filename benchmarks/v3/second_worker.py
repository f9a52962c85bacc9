"""A second, idle-priority worker for the frozen v3 study (issue 19), next to the runner:
it runs the *main* runs from the end of the plan's main list (seed 107 first) in its own
scratch folder (``<frozen>/runs2``), calling the frozen tree's own ``train_run`` (no code
of the study is changed, and a run's numbers do not depend on which worker ran it: one
thread, fixed seeds, a pure batch stream). It only starts a run at least 3 places behind
the runner's current one, which walks the list from the front, and stops when the two
meet; the runner skips a run whose ``result.json`` exists.

    cd /work/v3-run && OMP_NUM_THREADS=1 taskset -c 0 chrt -i 0 \\
        .venv/bin/python /work/main/benchmarks/v3/second_worker.py /work/v3-run
"""
import sys
from pathlib import Path

FROZEN = Path(sys.argv[1] if len(sys.argv) > 1 else "/work/v3-run")  # the frozen worktree
sys.path.append(str(FROZEN))

from benchmarks.v3 import runs as R  # noqa: E402  (the frozen tree's)
from benchmarks.v3.design import FULL  # noqa: E402

results, scratch = R.RESULTS, FROZEN / "runs2"
d = FULL
while True:
    chosen = R.selection(d, results)
    mains = R.main_runs(d, chosen)
    done = [(results / r.folder / "result.json").exists() for r in mains]
    mine = [i for i, r in enumerate(mains) if (scratch / r.folder / "checkpoint.pt").exists() and not done[i]]
    front = next(i for i, ok in enumerate(done) if not ok and i not in mine) if not all(done) else len(mains)
    todo = mine or [i for i in range(len(mains) - 1, -1, -1) if not done[i]][:1]
    if not todo or todo[0] < front + 3:
        print(f"second worker: stopping (runner at {front}, next from the end {todo[:1]})", flush=True)
        break
    print(f"second worker: {mains[todo[0]].folder} (runner at {mains[front].folder})", flush=True)
    R.train_run(d, mains[todo[0]], results, scratch)
