"""Every name in a public ``__all__`` has an entry in the API reference.

Two checks. The first always runs and reads the sources: the name's home module (where it is
defined) has an ``automodule`` in ``docs/api/`` that documents its members, the home lists the
name in its ``__all__`` (autodoc documents exactly those), and the name carries the text autodoc
needs (a docstring, or a ``#:`` comment above a constant). The second builds the pages when the
``docs`` extra is installed (``make docs``) and looks for the entries in the HTML, and for any
script loaded from the network.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
API = ROOT / "docs" / "api"


def public_modules():
    import stepreg.adapters  # installed from adapters/: a path of its own, walked too

    names = ["stepreg", "stepreg.adapters"]
    for package in (stepreg, stepreg.adapters):
        names += [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    return {n: importlib.import_module(n) for n in names
            if not any(part.startswith("_") for part in n.split("."))}


MODULES = public_modules()


def documented_modules():
    """module name -> whether its automodule documents the members."""
    out = {}
    for page in API.glob("*.rst"):
        for m in re.finditer(r"^\.\. automodule:: (\S+)\n((?:   :[\w-]+:.*\n)*)", page.read_text(), re.M):
            out[m.group(1)] = ":no-members:" not in m.group(2)
    return out


def defines(module, name: str) -> int:
    """The 0-based line where ``module`` assigns ``name`` at top level, or -1."""
    try:
        lines = inspect.getsource(module).split("\n")
    except (OSError, TypeError):
        return -1
    pattern = re.compile(rf"^(?:[A-Za-z_][\w, ]*,\s*)?{re.escape(name)}\b(?:\s*,[\w, ]*)?\s*(?::[^=]*)?=")
    return next((i for i, line in enumerate(lines) if pattern.match(line)), -1)


def home(module_name: str, name: str):
    """(home module name, documented?) for ``module_name.name``."""
    obj = inspect.unwrap(getattr(MODULES[module_name], name))  # lru_cache and the like: their function
    if inspect.isclass(obj) or inspect.isfunction(obj):
        doc = obj.__dict__.get("__doc__") if inspect.isclass(obj) else obj.__doc__
        return obj.__module__, bool(doc and doc.strip())
    for candidate in [module_name] + sorted(MODULES):
        mod = MODULES[candidate]
        line = defines(mod, name)
        if line >= 0 and getattr(mod, name, None) is obj:
            source = inspect.getsource(mod).split("\n")
            return candidate, line > 0 and source[line - 1].startswith("#:")
    return None, False


PUBLIC = sorted((m, n) for m, mod in MODULES.items() for n in getattr(mod, "__all__", []))


def test_the_walk_finds_the_packages_and_their_names():
    assert {"stepreg.losses", "stepreg.adapters.raft_stereo", "stepreg.engine.run"} <= set(MODULES)
    assert ("stepreg.edges", "PREWITT_MODES") in PUBLIC and any(n == "RAFT_STEREO" for _, n in PUBLIC)
    assert len(PUBLIC) > 200


@pytest.mark.parametrize("module_name,name", PUBLIC, ids=[f"{m}.{n}" for m, n in PUBLIC])
def test_every_public_name_has_an_entry(module_name, name):
    where, documented = home(module_name, name)
    assert where is not None, f"{module_name}.{name}: no module defines it"
    pages = documented_modules()
    assert pages.get(where), f"{module_name}.{name}: its home {where} has no automodule with members in docs/api/"
    assert name in getattr(MODULES[where], "__all__", []), f"{name} is not in {where}.__all__ (autodoc skips it)"
    assert documented, f"{where}.{name} has no docstring or #: comment (autodoc skips it)"


def test_the_check_catches_a_name_without_text(monkeypatch):
    """The check is not vacuous: a constant without its ``#:`` comment is caught."""
    source = inspect.getsource(MODULES["stepreg.edges"]).replace("#: How :func:`prewitt`", "# How :func:`prewitt`")
    monkeypatch.setattr(inspect, "getsource", lambda module: source)
    assert home("stepreg.edges", "PREWITT_MODES") == ("stepreg.edges", False)


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::PendingDeprecationWarning")  # Sphinx's extensions
def test_the_built_pages_have_every_entry_and_load_nothing_from_the_network(tmp_path):
    for extra in ("sphinx", "furo", "myst_parser", "sphinx-mathjax-offline"):  # (its module name has hyphens)
        pytest.importorskip(extra, reason="the docs extra (make docs) builds the pages")
    from sphinx.cmd.build import build_main

    out = tmp_path / "html"
    assert build_main(["-W", "--keep-going", "-q", "-b", "html", str(ROOT / "docs"), str(out)]) == 0
    ids, remote = set(), []
    for page in out.rglob("*.html"):
        text = page.read_text(encoding="utf-8")
        ids |= set(re.findall(r'id="([A-Za-z_][\w.]*)"', text))
        remote += [f"{page.name}: {src}" for src in re.findall(r'<script[^>]*src="((?:https?:)?//[^"]*)"', text)]
    assert not remote, remote
    missing = []
    for module_name, name in PUBLIC:
        where, _ = home(module_name, name)
        obj = inspect.unwrap(getattr(MODULES[module_name], name))
        qual = getattr(obj, "__qualname__", name) if inspect.isclass(obj) or inspect.isfunction(obj) else name
        if not {f"{module_name}.{name}", f"{where}.{qual}"} & ids:
            missing.append(f"{module_name}.{name}")
    assert not missing, missing
    assert (out / "_static").is_dir() and list(out.rglob("tex-chtml*.js")), "MathJax is not served from the build"
