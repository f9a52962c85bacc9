"""The README as a user reads it: every ```python block runs as written and prints
what its ``# -> text`` comments say, and every name it shows is importable from
where it shows it."""
import contextlib
import importlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
TEXT = README.read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, flags=re.S)


def test_readme_has_examples():
    assert len(BLOCKS) >= 4


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_block_runs_and_prints_what_it_says(index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(BLOCKS[index], f"README.md block {index}", "exec"), {"__name__": "__readme__"})
    for expected in re.findall(r"#\s*->\s*(.+?)\s*$", BLOCKS[index], flags=re.M):
        assert expected in out.getvalue(), f"README block {index} promises {expected!r}, printed {out.getvalue()!r}"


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


DOTTED = sorted(set(re.findall(r"(?<![\w/])(stepreg(?:\.[A-Za-z_]\w*)+)", TEXT)))
FROM_IMPORTS = sorted(set(re.findall(r"from (stepreg[\w.]*) import ([\w, ]+)", TEXT)))


@pytest.mark.parametrize("dotted", DOTTED)
def test_every_dotted_name_in_the_readme_exists(dotted):
    resolve(dotted)


@pytest.mark.parametrize("module,names", FROM_IMPORTS)
def test_every_from_import_in_the_readme_works(module, names):
    mod = importlib.import_module(module)
    for name in (n.strip() for n in names.split(",") if n.strip()):
        assert hasattr(mod, name), f"README: from {module} import {name}"


def test_api_table_names_are_importable_from_stepreg_and_their_home():
    import stepreg

    section = TEXT.split("\n## API\n", 1)[1].split("\n## ", 1)[0]
    rows = [line.split("|") for line in section.splitlines() if line.startswith("| `")]
    assert len(rows) >= 10
    for row in rows:
        names = re.findall(r"`([A-Za-z_]\w*)", row[1].split(" (`")[0])  # not the methods/arguments in brackets
        (home,) = re.findall(r"`([\w.]+)`", row[2])
        module = importlib.import_module(home)
        for name in names:
            assert hasattr(stepreg, name), f"README API table: stepreg.{name} does not exist"
            assert getattr(module, name) is getattr(stepreg, name), f"README API table: from {home} import {name}"
