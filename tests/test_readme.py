"""The README and the docs pages as a user reads them: every ```python block runs as
written and prints what its ``# -> text`` comments say, every name they show is
importable from where they show it, and the README stays a short entry page (its
three snippets: the loss in your loop, wrap / attach_sru, DAPE)."""
import contextlib
import importlib
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README] + sorted(p for p in (ROOT / "docs").rglob("*.md") if "_generated" not in p.parts
                          and "_build" not in p.parts)
TEXT = README.read_text()
ALL_TEXT = "\n".join(p.read_text() for p in PAGES)
BLOCKS = [(f"{p.relative_to(ROOT)} block {i}", block) for p in PAGES
          for i, block in enumerate(re.findall(r"```python\n(.*?)```", p.read_text(), flags=re.S))]


def test_readme_is_short_with_the_three_snippets():
    assert len(TEXT.splitlines()) <= 250
    assert len(re.findall(r"```python\n", TEXT)) == 3
    assert "make demo" in TEXT and "make test" in TEXT


@pytest.mark.parametrize("name,block", BLOCKS, ids=[name for name, _ in BLOCKS])
def test_every_python_block_runs_and_prints_what_it_says(name, block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(block, name, "exec"), {"__name__": "__readme__"})
    for expected in re.findall(r"#\s*->\s*(.+?)\s*$", block, flags=re.M):
        assert expected in out.getvalue(), f"{name} promises {expected!r}, printed {out.getvalue()!r}"


def resolve(dotted: str):
    """Import the longest module prefix of ``dotted``, then getattr the rest."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(dotted)


DOTTED = sorted(set(re.findall(r"(?<![\w/])(stepreg(?:\.[A-Za-z_]\w*)+)", ALL_TEXT)))
FROM_IMPORTS = sorted(set(re.findall(r"from (stepreg[\w.]*) import ([\w, ]+)", ALL_TEXT)))


@pytest.mark.parametrize("dotted", DOTTED)
def test_every_dotted_name_in_the_readme_exists(dotted):
    resolve(dotted)


@pytest.mark.parametrize("module,names", FROM_IMPORTS)
def test_every_from_import_in_the_readme_works(module, names):
    mod = importlib.import_module(module)
    for name in (n.strip() for n in names.split(",") if n.strip()):
        assert hasattr(mod, name), f"README: from {module} import {name}"


def test_api_table_names_are_importable_from_their_one_home():
    """Every name of the API overview is importable from the module its row names, and a name that
    the package ``stepreg`` exports is the same object there (one import path, one object)."""
    import stepreg

    section = (ROOT / "docs" / "api" / "overview.md").read_text()
    rows = [line.split("|") for line in section.splitlines() if line.startswith("| `")]
    assert len(rows) >= 10
    for row in rows:
        names = re.findall(r"`([A-Za-z_]\w*)", row[1].split(" (`")[0])  # not the methods/arguments in brackets
        (home,) = re.findall(r"`([\w.]+)`", row[2])
        module = importlib.import_module(home)
        for name in names:
            assert hasattr(module, name), f"API table: from {home} import {name}"
            if home != "stepreg":
                assert name not in stepreg.__all__, f"API table: {name} is exported by stepreg, not {home}"


def table_rows(text: str):
    """The Markdown tables of ``text``: lists of rows, each row its count of cell separators
    (an escaped ``\\|`` is a character of its cell, as in GFM)."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.lstrip().startswith("|"):
            current.append((line, len(re.findall(r"(?<!\\)\|", line))))
        elif current:
            tables.append(current)
            current = []
    return tables


def test_every_table_row_has_the_header_row_s_cells():
    """A ``|`` inside a cell (``|x|`` in a formula) ends the cell unless escaped: the row then
    shows half its text. Every row has as many cells as its header."""
    bad = [f"{page.relative_to(ROOT)}: {line.strip()[:80]}" for page in PAGES for table in table_rows(page.read_text())
           for line, cells in table[1:] if cells != table[0][1]]
    assert not bad, bad
    assert table_rows("| a | b |\n|---|---|\n| `\\|x\\|` | 2 |\n")[0][2][1] == 3
    assert table_rows("| a | b |\n|---|---|\n| `|x|` | 2 |\n")[0][2][1] == 5
