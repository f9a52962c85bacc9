"""benchmarks/experiments.py: the cell logic on a miniature grid (32x64, a few steps), resume by cell, report."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)


def _runner():
    spec = importlib.util.spec_from_file_location("stepreg_experiments", ROOT / "benchmarks" / "experiments.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_cells_resume_and_report(tmp_path):
    E = _runner()
    s = dataclasses.replace(
        E.QUICK, name="test", crop=(32, 64), train_samples=8, steps_raft=3, train_iters=2, valid_iters=2,
        source_eval=2, target_eval=2, motorcycle=False, curve_every=2, curve_samples=1, log_every=1, clip_batch=2,
        objectives=("baseline", "ros_dcb"), dape_pretrain_steps=2, dape_finetune_steps=2, dape_target_samples=4)
    results, work = tmp_path / "results", tmp_path / "work"
    cells = E.grid(s)
    ids = [c.id for c in cells]
    assert ids == ["train__raft_stereo__baseline__m5__seed0", "train__raft_stereo__ros_dcb__m5__seed0",
                   "dape__raft_stereo__ros_dcb__pretrained__seed0", "dape__raft_stereo__ros_dcb__sparse__seed0",
                   "dape__raft_stereo__ros_dcb__edge-t0.25__seed0"]
    assert all(E.Cell.parse(i) == c for i, c in zip(ids, cells))

    # the first two cells, then the rest: finished cells are skipped
    assert E.work_loop(cells[:2], s, results, work) == 2
    assert E.work_loop(cells, s, results, work) == 3
    assert E.work_loop(cells, s, results, work) == 0
    assert not list((results / ".locks").glob("*.lock"))

    rec = json.loads((results / f"{ids[1]}.json").read_text())
    assert rec["steps"] == 3 and rec["m"] == 5.0 and rec["machine"]["torch"] == torch.__version__
    assert [p["step"] for p in rec["curve"]["val"]] == [0, 2, 3]
    assert set(rec["metrics"]) == {"source", "target"}
    for key in ("px/epe", "px/edge/epe", "px/flat/epe", "px/nocc/epe"):
        assert key in rec["metrics"]["target"]
    # update 1 of RAFT-Stereo starts from 0: clipped where gt > 6 m = 30 px
    fr = rec["clip_fraction"]["per_update"]
    probe = E._batch(E.eval_sets(s)["source"], 2)
    assert len(fr) == 2 and abs(fr[0] - float((probe["disp"] > 30).float().mean())) < 1e-6
    dape = json.loads((results / f"{ids[4]}.json").read_text())
    assert dape["edge_t"] == 0.25 and 0.0 <= dape["sparse_density"] <= 0.6  # an untrained estimator may drop all
    pre = json.loads((results / f"{ids[2]}.json").read_text())
    assert dape["pretrained_digest"] == pre["digest"]

    # the post-hoc oracle arms: pseudo labels = the ground truth's soft edge map, from the same pre-training
    so = dataclasses.replace(s, dape_oracle=True)
    oracle = [c for c in E.grid(so) if c.oracle]
    assert [c.setting for c in oracle] == ["oracle-sparse", "oracle-t0.25"] and oracle[1].edge_t == 0.25
    assert E.work_loop(oracle, so, results, work) == 2
    orec = json.loads((results / f"{oracle[1].id}.json").read_text())
    assert orec["labels"] == "oracle" and orec["edge_t"] == 0.25 and orec["pretrained_digest"] == pre["digest"]
    from stepreg.dape import edge_target
    from stepreg.data import read_edge_png

    scene = E._dape_target(so, 0)[1]
    png = read_edge_png(E._dape_dir(work, so, 0) / "oracle_labels" / f"{scene['name']}.png")
    assert abs(png - edge_target(scene["disp"][None])[0, 0].numpy()).max() <= 0.5 / 255 + 1e-6
    otext = E.report_text(so, results, results / "plots", tmp_path / "EXPERIMENTS.md")
    assert "oracle edges, t = 0.25 − without (post hoc)" in otext and "| oracle-t0.25 | oracle-sparse |" in otext
    for c in oracle:
        (results / f"{c.id}.json").unlink()

    # the summary's differences are those of the JSONs (one seed: no spread)
    text = E.report_text(s, results, results / "plots", tmp_path / "EXPERIMENTS.md")
    base = json.loads((results / f"{ids[0]}.json").read_text())
    want = rec["metrics"]["target"]["px/epe"] - base["metrics"]["target"]["px/epe"]
    row = next(line for line in text.splitlines() if "| ros_dcb − baseline" in line)
    assert row.split(" | ")[3] == f"{want:+.2f} (1 seed, spread unknown)"
    want = dape["metrics"]["target"]["px/edge/epe"] - json.loads(
        (results / f"{ids[3]}.json").read_text())["metrics"]["target"]["px/edge/epe"]
    row = next(line for line in text.splitlines() if "| t = 0.25 − without" in line)
    assert row.split(" | ")[3] == f"{want:+.2f} (1 seed, spread unknown)"

    # report: every section, the pending cells listed after one result is removed
    (results / f"{ids[0]}.json").unlink()
    target = E.write_report(s, results, tmp_path / "EXPERIMENTS.md")
    text = target.read_text()
    for heading in ("## At a glance", "ros_dcb − baseline", "t = 0.25 − without", "## 1. Generalisation",
                    "## 3. DAPE", "## Cells (4 of 5 done", "Pending (1)", ids[0]):
        assert heading in text
    assert (results / "plots" / "learning_curve_test_raft_stereo.png").is_file()
    assert (results / "plots" / "dape_regions_test.png").is_file()


def test_default_jobs_follow_the_usable_cpus(monkeypatch):
    E = _runner()
    monkeypatch.setattr(E.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4}, raising=False)
    assert E.default_jobs(1) == 5 and E.default_jobs(2) == 2 and E.default_jobs(8) == 1


def test_dape_report_warns_when_the_estimator_barely_fires():
    E = _runner()
    assert E._empty_labels_warning([{"precision": 0.6, "recall": 0.5}, {"precision": 0.5, "recall": 0.4}]) == ""
    text = E._empty_labels_warning([{"precision": 0.1, "recall": 0.01}, {"precision": 0.2, "recall": 0.03}])
    assert "barely fires" in text and "2.0 %" in text


def test_preload_imports_what_cells_import_lazily():
    E = _runner()
    E.preload()
    for name in ("stepreg.adapters.raft_stereo", "stepreg.adapters.igev_stereo", "stepreg.engine"):
        assert name in sys.modules
