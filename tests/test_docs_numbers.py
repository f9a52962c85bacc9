"""The numbers the docs quote are rendered from benchmarks/results/ by docs/gen_numbers.py:
the committed docs/_generated/ files equal a fresh render, and the pages include them."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def gen_numbers():
    spec = importlib.util.spec_from_file_location("gen_numbers", ROOT / "docs" / "gen_numbers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_generated_numbers_equal_a_fresh_render():
    for name, text in gen_numbers().render().items():
        committed = (ROOT / "docs" / "_generated" / name).read_text()
        assert committed == text, f"docs/_generated/{name} is stale: run python docs/gen_numbers.py"


def test_every_generated_file_is_included_by_a_page():
    pages = "".join(p.read_text() for p in (ROOT / "docs").rglob("*.md") if "_generated" not in p.parts)
    for name in gen_numbers().RENDER:
        assert f"_generated/{name}" in pages, f"no page includes docs/_generated/{name}"
