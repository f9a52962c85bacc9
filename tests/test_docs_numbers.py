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


def _numbers(text: str):
    """The study numbers of ``text``: signed or interval decimals with three places (ratios, Δs),
    written with the Unicode minus or the ASCII one."""
    import re

    return set(re.findall(r"[+-]?\d+\.\d{3}\b", text.replace("−", "-")))


def test_the_readme_summary_quotes_only_numbers_the_reports_generate():
    """README's "Does it work?" is typed by hand: each of its three-decimal numbers must be one the
    generated reports print (a rerun that moves a number leaves the README stale, and this fails);
    its p-values are rounded and left out."""
    readme = (ROOT / "README.md").read_text()
    summary = readme.split("## Does it work?", 1)[1].split("\n## ", 1)[0]
    results = ROOT / "benchmarks" / "results"
    reports = "".join((results / v / "REPORT.md").read_text() for v in ("v3", "v4"))
    import re

    quoted = _numbers(re.sub(r"\bp = [\d.e-]+", "", summary))  # p-values are rounded for reading
    assert len(quoted) >= 15, quoted
    missing = {x for x in quoted if x not in _numbers(reports) and x.lstrip("+") not in _numbers(reports)}
    assert not missing, f"README quotes numbers no report gives: {sorted(missing)}"
