"""Experiments v2 (issue 12): does stepwise regression generalise better, and does DAPE sharpen edges?

    python -m benchmarks.experiments --quick      # smoke grid, < 4 min, benchmarks/results/quick/ (not committed)
    python -m benchmarks.experiments --list       # the full grid: done / running / waiting / pending
    python -m benchmarks.experiments --jobs 2     # run (resumable: one JSON per cell in benchmarks/results/)
    python -m benchmarks.experiments --report     # regenerate EXPERIMENTS.md from the JSONs
    python -m benchmarks.experiments --pilot timing|curves   # the pilot the step counts were chosen from

Modules: :mod:`.grid` (settings and cells), :mod:`.scheduler` (locks, workers,
deadline), :mod:`.cells` (what a cell does, over :mod:`stepreg.engine`),
:mod:`.report` (EXPERIMENTS.md) over :mod:`.tables` (paired differences, Markdown
tables) and :mod:`.pilot_report` (the pilot's numbers and section), :mod:`.plots`
(Pillow), :mod:`.pilot` (runs the pilot).
"""
