"""REPORT.md of the v3 study, built from the result JSONs alone (filled in after the plan commit)."""
from __future__ import annotations

from pathlib import Path

from .design import Design


def write_report(d: Design, results: Path) -> Path:
    raise NotImplementedError("the report generator is not written yet")
