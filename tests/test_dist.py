"""The package as a user installs it: the wheel built from this tree installs outside the
repository with the adapters, ``py.typed``, the licence and its metadata, and the README's
first snippet runs against it from another folder."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, folder the wheel was installed into), built from this tree (pip takes the build backend from the index, as `make test` does)."""
    base = tmp_path_factory.mktemp("dist")
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                            str(base / "wheel"), str(ROOT)], capture_output=True, text=True, cwd=base)
    if build.returncode != 0 and "No module named" in build.stderr:
        pytest.skip(f"cannot build a wheel here: {build.stderr.strip().splitlines()[-1]}")
    assert build.returncode == 0, build.stderr
    wheel = next((base / "wheel").glob("stepreg-*.whl"))
    target = base / "site"
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                           str(wheel)], capture_output=True, text=True, cwd=base)
    assert inst.returncode == 0, inst.stderr
    return wheel, target


def _run(target: Path, code: str, cwd: Path) -> str:
    env = {**os.environ, "PYTHONPATH": str(target), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_the_wheel_holds_the_package_its_licence_and_metadata(installed):
    wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    for needed in ("stepreg/py.typed", "stepreg/adapters/raft_stereo/model.py", "stepreg/adapters/igev_stereo/model.py",
                   "stepreg/engine/run.py", "stepreg/cli/pseudo_labels.py"):
        assert needed in names, needed
    assert not [n for n in names if n.startswith(("tests/", "benchmarks/", "examples/"))]
    info = next(n for n in names if n.endswith(".dist-info/METADATA"))
    meta = zipfile.ZipFile(wheel).read(info).decode()
    assert "License-Expression: MIT" in meta and "Requires-Dist: torch>=2.3" in meta
    assert any(n.endswith("licenses/LICENSE") for n in names)


def test_the_installed_wheel_imports_and_runs_the_readme_snippet_outside_the_repository(installed, tmp_path):
    _, target = installed
    where = _run(target, "import stepreg, stepreg.adapters, stepreg.engine, stepreg.dape; "
                         "print(stepreg.__file__); print(stepreg.adapters.__file__)", tmp_path).split()
    assert all(Path(p).is_relative_to(target) for p in where), where
    readme = (ROOT / "README.md").read_text()
    first = re.findall(r"```python\n(.*?)```", readme, flags=re.S)[0]
    out = _run(target, first, tmp_path)
    for expected in re.findall(r"#\s*->\s*(.+?)\s*$", first, flags=re.M):
        assert expected in out
