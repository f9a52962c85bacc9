"""Sphinx configuration: ``make docs`` (``sphinx-build -W --keep-going docs docs/_build/html``)."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks/ for docs/gen_numbers.py; stepreg comes from the install

project = "stepreg"
author = "stepreg developers"
copyright = "2026, stepreg developers"
release = version = "0.1.0"

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax", "myst_parser"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_generated"]  # the generated files are included by the pages
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 4

autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_format = "short"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

html_theme = "alabaster"
html_static_path = []
suppress_warnings = ["myst.header"]  # pages moved from Markdown start below an H1 level at times

# Some docstrings in stepreg/losses/ (another engineer's files while issue 18 is open) do not
# parse as reStructuredText yet: StepwiseConfig's "Fields (...):" block, StepwiseLoss's
# literal block after "::", and a bare |gt| (a substitution reference to reST). Until they are fixed at the source, this hook reshapes exactly
# those two, by name, and nothing else; every other docstring builds under -W as written.
_PENDING_SOURCE_FIX = {"stepreg.losses.config.StepwiseConfig", "stepreg.losses.StepwiseConfig",
                       "stepreg.StepwiseConfig", "stepreg.losses.stepwise.StepwiseLoss",
                       "stepreg.losses.StepwiseLoss", "stepreg.StepwiseLoss"}


def _reshape_pending(app, what, name, obj, options, lines):
    import re

    if name.startswith("stepreg.losses"):  # a bare |gt| there reads as a substitution: escape the bars
        lines[:] = [re.sub(r"(?<![`\\])\|(\w+)\|(?!`)", r"\\|\1\\|", line) for line in lines]
    if name not in _PENDING_SOURCE_FIX or what != "class":
        return
    out, in_fields, in_literal = [], False, False
    for i, line in enumerate(lines):
        if i > 0 and lines[i - 1].rstrip().endswith("::") and not line.strip():
            in_literal = True
        elif in_literal and line.strip() and not line.startswith(" "):
            line = "    " + line
        if line.startswith("Fields ("):
            in_fields = True
        elif in_fields and re.match(r"^    \w+: ", line):
            if out and out[-1].strip() and not out[-1].startswith("    "):
                out.append("")
            line = ":" + line.strip().replace(": ", ": ", 1)
            line = re.sub(r"^:(\w+): ", r":\1: ", line)
        elif in_fields and line.startswith("        "):
            line = "   " + line.strip()
        elif in_fields and not line.strip():
            in_fields = False
        out.append(line)
    lines[:] = out


# The repository's Markdown records (BENCHMARKS.md, EXPERIMENTS.md, CLAIMS.md) are included
# into pages as they are; their links to each other point at repository paths, which here
# are pages: map them (anchors dropped), in included files only.
_REPO_LINKS = {"benchmarks/results/CLAIMS.md": "/experiments.md#claims", "EXPERIMENTS.md": "/experiments.md#the-report",
               "BENCHMARKS.md": "/benchmarks.md", "README.md": "/index.md"}


def _map_repo_links(app, relative_path, parent_docname, content):
    import re

    for target, page in _REPO_LINKS.items():
        content[0] = re.sub(r"\]\(" + re.escape(target) + r"(#[^)]*)?\)", "](" + page + ")", content[0])


def setup(app):
    app.connect("autodoc-process-docstring", _reshape_pending)
    app.connect("include-read", _map_repo_links)
autodoc_inherit_docstrings = False  # not torch.nn.Module.forward's generic text
