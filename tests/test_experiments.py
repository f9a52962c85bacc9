"""benchmarks/experiments (the v2 grid): the listing, a tiny train cell and the DAPE cells end to
end (estimators, share choice, label choice, arms), resume by cell, and the report's numbers
against the JSONs. Miniature settings: 32x64 scenes, a few steps."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from benchmarks.experiments import cells as C
from benchmarks.experiments import grid as G
from benchmarks.experiments import pilot_report as P
from benchmarks.experiments import report as R
from benchmarks.experiments import scheduler as S

torch.set_num_threads(1)

TINY = dataclasses.replace(
    G.QUICK, name="test", crop=(32, 64), steps=3, train_iters=2, valid_iters=2, eval_samples=2, motorcycle=False,
    curve_points=2, clip_batch=2, objectives=("baseline", "ros_dcb"), seeds=(0,), clip_ms=(2.0, 5.0), clip_seeds=(0,),
    dape_seeds=(0,), estimator_steps=2, estimator_batch=2, estimator_scenes=4, estimator_shares=(0.2, 0.5),
    estimator_select=2, dape_target_samples=4, finetune_steps=2, finetune_curve_points=1, dape_ts=(0.25,))


def test_the_full_grid_listing():
    cells = G.grid(G.FULL)
    ids = [c.id for c in cells]
    assert len(ids) == len(set(ids)) == 12 + 5 + 2 * 2 + 6 * 3 + 3 * 2
    assert ids[0] == "train__raft_stereo__ros_dcb__m5__seed0"  # DAPE starts from it
    assert all(G.Cell.parse(i) == c for i, c in zip(ids, cells))
    # every cell comes after the cells it needs
    position = {c.id: k for k, c in enumerate(cells)}
    for c in cells:
        assert all(position[d.id] < position[c.id] for d in G.dependencies(G.FULL, c))
    arm = G.Cell.parse("dape__raft_stereo__ros_dcb__edge-t0.5__seed1")
    assert arm.edge_t == 0.5 and arm.arm and not arm.oracle
    deps = {d.setting for d in G.dependencies(G.FULL, arm)}
    assert {"m5", "est-authors", "est-bce", "est-bce0.2"} <= deps
    est = G.Cell.parse("dape__raft_stereo__ros_dcb__est-bce0.3__seed0")
    assert est.share == 0.3 and G.Cell.parse("dape__raft_stereo__ros_dcb__est-bce__seed1").share is None
    assert [c.id for c in G.grid(G.FULL, only=["clip_range"], seeds=[1])] == [
        f"train__raft_stereo__ros_dcb__m{m}__seed1" for m in ("1", "2", "3", "5")]


def test_convergence_rule():
    curve = [{"step": 0, "epe": 30.0}] + [{"step": k * 10, "epe": 10.0 / k} for k in range(1, 11)]
    cv = C.convergence(curve, 0.9)
    assert cv["from_step"] == 70 and cv["epe_ok"] and not cv["flat"] and not cv["learned"]
    flat = [{"step": 0, "epe": 30.0}] + [{"step": k * 10, "epe": 0.9} for k in range(1, 11)]
    assert C.convergence(flat, 0.9)["learned"] and not C.convergence(flat, 1.1)["learned"]


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    results, work = root / "results", root / "work"
    cells = G.grid(TINY)
    body = lambda c: C.run(c, TINY, results, work)  # noqa: E731
    assert S.work_loop(cells[:1], TINY, results, body) == 1  # one cell, then the rest: finished ones are skipped
    assert S.work_loop(cells, TINY, results, body) == len(cells) - 1
    assert S.work_loop(cells, TINY, results, body) == 0
    assert not list((results / ".locks").glob("*.lock"))
    return cells, results, work


def test_the_tiny_grid_end_to_end(ran):
    cells, results, work = ran
    ids = [c.id for c in cells]
    assert ids == ["train__raft_stereo__ros_dcb__m5__seed0", "train__raft_stereo__baseline__m5__seed0",
                   "dape__raft_stereo__ros_dcb__est-authors__seed0", "dape__raft_stereo__ros_dcb__est-bce0.2__seed0",
                   "dape__raft_stereo__ros_dcb__est-bce0.5__seed0", "dape__raft_stereo__ros_dcb__sparse__seed0",
                   "dape__raft_stereo__ros_dcb__edge-t0.25__seed0", "dape__raft_stereo__ros_dcb__oracle-sparse__seed0",
                   "dape__raft_stereo__ros_dcb__oracle-t0.25__seed0", "train__raft_stereo__ros_dcb__m2__seed0"]
    res = S.load_results(results)
    rec = res[ids[0]]
    assert rec["steps"] == 3 and rec["m"] == 5.0 and rec["machine"]["torch"] == torch.__version__
    assert rec["cpu_seconds"] > 0 and "--cell " + ids[0] in rec["reproduce"]
    assert [p["step"] for p in rec["history"]["curve"]] == [0, 2, 3]
    assert set(rec["metrics"]) == {"source", "photo_val", "target"}
    for key in ("px/epe", "ratio", "px/bad3", "px/edge/epe", "px/flat/epe", "px/nocc/epe"):
        assert key in rec["metrics"]["target"]
    assert rec["convergence"]["final_epe"] == rec["metrics"]["source"]["px/epe"]
    # update 1 of RAFT-Stereo starts from 0: clipped where gt > 6 m = 30 px
    probe = C._batch(C.eval_sets(TINY)["source"], 2)
    fr = rec["clip_fraction"]["per_update"]
    assert len(fr) == 2 and abs(fr[0] - float((probe["disp"] > 30).float().mean())) < 1e-6
    assert (work / "test" / ids[0] / "model.pt").is_file()
    # the estimators: both losses, P/R on source and target; the share chosen on source only
    est = res[ids[3]]
    assert est["loss"] == "bce" and est["positive_share"] == 0.2 and res[ids[2]]["positive_share"] is None
    for q in ("source_quality", "target_quality"):
        assert {"precision", "recall", "f1", "best_f1"} <= set(est[q]) and len(est[q]["curve"]) == 19
    arm = res[ids[6]]
    choice = arm["label_choice"]
    f1 = {"0.2": est["source_quality"]["f1"], "0.5": res[ids[4]]["source_quality"]["f1"]}
    assert choice["share"]["f1"] == f1
    assert choice["share"]["share"] == (0.2 if f1["0.2"] >= f1["0.5"] else 0.5)
    assert arm["edge_t"] == 0.25 and arm["labels"] == "pseudo" and 0.0 <= arm["sparse_density"] <= 0.6
    assert arm["start_digest"] == rec["digest"] == arm["pretrained_digest"]
    sparse = res[ids[5]]
    assert sparse["edge_t"] is None and sparse["sparse_density"] == arm["sparse_density"]  # the same mask
    oracle = res[ids[8]]
    assert oracle["labels"] == "oracle" and oracle["start_digest"] == rec["digest"]
    from stepreg.dape import edge_target
    from stepreg.data import read_edge_png

    scene = C.target_scenes(TINY, 0)[1]
    png = read_edge_png(C.oracle_labels_dir(work, TINY, 0) / f"{scene['name']}.png")
    assert abs(png - edge_target(scene["disp"][None])[0, 0].numpy()).max() <= 0.5 / 255 + 1e-6


def test_a_missing_checkpoint_is_regenerated(ran, tmp_path):
    cells, results, work = ran
    pre = G.pretrained_cell(TINY, 0)
    ckpt = C.checkpoint_path(work, TINY, pre)
    ckpt.unlink()
    body = C.run(G.Cell.parse("dape__raft_stereo__ros_dcb__oracle-sparse__seed0"), TINY, results, work)
    assert ckpt.is_file() and body["regenerated"] == [{"cell": pre.id, "digest": body["start_digest"],
                                                       "matches": True}]


def test_the_report_numbers_are_the_jsons(ran, tmp_path):
    cells, results, work = ran
    res = S.load_results(results)
    ids = [c.id for c in cells]
    text = R.report_text(TINY, results, tmp_path / "EXPERIMENTS.md")
    rec, base = res[ids[0]], res[ids[1]]
    row = next(line for line in text.splitlines() if line.startswith("| ros_dcb − baseline |"))
    cols = row.split(" | ")
    want = rec["metrics"]["target"]["px/epe"] - base["metrics"]["target"]["px/epe"]
    assert cols[2] == f"{want:+.2f} (1 seed, spread unknown)"
    want = rec["metrics"]["source"]["ratio"] - base["metrics"]["source"]["ratio"]
    assert cols[4] == f"{want:+.3f} (1 seed, spread unknown)"
    assert cols[7].startswith("does not count") or cols[7].startswith("counts")
    want = res[ids[6]]["metrics"]["target"]["px/edge/epe"] - res[ids[5]]["metrics"]["target"]["px/edge/epe"]
    row = next(line for line in text.splitlines() if line.startswith("| + edge-aware loss t = 0.25 − sparse only |"))
    assert row.split(" | ")[2] == f"{want:+.2f} (1 seed, spread unknown)"
    q = res[ids[2]]["target_quality"]
    assert f"P {q['precision']:.2f} / R {q['recall']:.2f} (F1 {q['f1']:.2f})" in text
    for heading in ("## Does a comparison count?", "## At a glance", "## What the results show",
                    "## 1. Generalisation", "## 2. Clip range", "## 3. DAPE", "## Cells (10 of 10 done"):
        assert heading in text
    # a pending cell is listed, with the command that continues the grid
    (results / f"{ids[-1]}.json").rename(tmp_path / "moved.json")
    text = R.report_text(TINY, results, tmp_path / "EXPERIMENTS.md")
    assert "## Cells (9 of 10 done" in text and "Pending (1)" in text and ids[-1] in text
    (tmp_path / "moved.json").rename(results / f"{ids[-1]}.json")
    path = R.write_report(TINY, results)
    assert path == results / "EXPERIMENTS.md" and (results / "plots" / "curves_test_generalisation.png").is_file()


def test_default_jobs_follow_the_usable_cpus(monkeypatch):
    monkeypatch.setattr(S.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4}, raising=False)
    assert S.default_jobs(1) == 5 and S.default_jobs(2) == 2 and S.default_jobs(8) == 1


def test_the_command_line_lists_the_grid(capsys, tmp_path):
    from benchmarks.experiments.__main__ import main

    assert main(["--list", "--results", str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "pending  train__raft_stereo__ros_dcb__m5__seed0"
    assert any(line.startswith("waiting  dape__") for line in out) and out[-1].startswith("0 of 45 cells done")


def test_sync_copies_new_and_changed_cell_jsons(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    S.write_json(src / "a.json", {"cell": "a"})
    S.write_json(src / "pilot" / "timing.json", {"rows": []})
    assert [p.relative_to(dst).as_posix() for p in S.sync(src, dst)] == ["a.json", "pilot/timing.json"]
    assert S.sync(src, dst) == []
    S.write_json(src / "a.json", {"cell": "a", "more": 1})
    assert S.sync(src, dst) == [dst / "a.json"] and (dst / "a.json").read_text() == (src / "a.json").read_text()


def test_a_stopped_pilot_run_is_read_from_its_log(tmp_path):
    log = ("  [pilot baseline] step   400/4000 | loss 24.690 | 0.5 s/step\n"
           "  [pilot baseline] step  1000/4000 | loss 21.624 | 1.0 s/step | in-domain EPE 4.780\n")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "curve__baseline.log").write_text(log)
    pilot = P.load_pilot(tmp_path)
    assert pilot["curves"] == {} and list(pilot["logs"]) == ["baseline"]
    assert P.logged_seconds(log) == pytest.approx(400 * 0.5 + 600 * 1.0)
    assert P.pilot_cpu_hours(pilot) == pytest.approx(800 / 3600)


def test_cells_worse_than_a_constant_guess_are_named_and_left_out_post_hoc(ran, tmp_path):
    cells, results, work = ran
    copy = tmp_path / "res"
    copy.mkdir()
    for p in results.glob("*.json"):
        (copy / p.name).write_text(p.read_text())
    base = G.train_cell(TINY, "baseline", 0)
    rec = S.load_results(copy)[base.id]
    rec["metrics"]["source"]["ratio"] = 0.5
    S.write_json(copy / f"{base.id}.json", rec)
    assert base not in R.failed_cells(TINY, S.load_results(copy))
    rec["metrics"]["source"]["ratio"] = 1.25
    S.write_json(copy / f"{base.id}.json", rec)
    res = S.load_results(copy)
    assert base in R.failed_cells(TINY, res)
    text = R.report_text(TINY, copy, tmp_path / "EXPERIMENTS.md")
    assert f"`{base.id}` (1.25)" in text
    assert "(post hoc, seeds whose baseline failed left out: 0)" not in text  # no seed left to compare
    line = next(x for x in text.splitlines() if x.startswith("| `baseline` seed 0 |"))
    assert line.split(" | ")[2] == "1.250"
