"""Markers for the test suite (registered in pyproject.toml), assigned here by module and
by test so that the list of what is end to end lives in one place:

* ``e2e``: end-to-end runs: the example programs as subprocesses (trainings, resume,
  torchrun, SIGKILL / SIGTERM, full or read-only disks), the released checkpoint through
  ``predict.py`` and the pseudo-label tool, two-process DDP.
* ``research``: the research scripts under ``benchmarks/`` (the v3 and v4 studies): research
  code, not the library.

``make test`` runs everything; ``make test-fast`` runs ``-m "not e2e and not research"``.
A new test file that runs programs or trains end to end belongs in ``E2E_MODULES``; a
single such test in an otherwise unit-test file, in ``E2E_TESTS`` (the name without
parameters). A test may also carry ``@pytest.mark.e2e`` itself.
"""
from __future__ import annotations

import pytest
from hypothesis import settings

# Property tests assert values, not speed: no per-example deadline (a shared or slow CPU made
# the 200 ms default fail tests whose maths held).
settings.register_profile("stepreg", deadline=None)
settings.load_profile("stepreg")

E2E_MODULES = {
    "test_programs.py",           # examples/*.py as subprocesses: train/resume/torchrun/evaluate/predict/dape
    "test_reliability.py",        # the programs under locks, signals, full and read-only disks
    "test_release_checkpoint.py",  # the committed checkpoint through predict.py and the pseudo-label tool
    "test_pseudo_labels.py",      # stepreg-pseudo-labels end to end, SIGKILL mid-run
    "test_reliability_v3.py",     # the third adversarial families: programs on odd images, paths, data
    "test_dist.py",               # the wheel built, installed outside the repository, imported
}
E2E_TESTS = {
    "test_plugin.py::test_ddp_two_processes_record_every_update_and_share_sru_gradients",
    "test_training.py::test_load_model_rebuilds_sru_and_estimator_from_checkpoints",
}
RESEARCH_MODULES = {
    "test_study_v3.py",           # benchmarks/v3: the pre-registered study (issue 19)
    "test_study_v4.py",           # benchmarks/v4: the pre-registered study (issue 31)
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.name
        test = f"{module}::{item.originalname}"
        if module in E2E_MODULES or test in E2E_TESTS:
            item.add_marker(pytest.mark.e2e)
        if module in RESEARCH_MODULES:
            item.add_marker(pytest.mark.research)
