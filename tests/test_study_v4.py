"""benchmarks/v4 (issue 31's study): the committed real pairs, the registered run list, the
selection and budget rules, and a miniature study end to end with two workers at once and a
fine-tuning run killed and resumed with the same numbers. Seconds, 32x64 scenes; the miniature
scores no committed v3 model (``v3_models=False``)."""
from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import shutil

import numpy as np
import pytest
import torch

from benchmarks.v4 import design as D
from benchmarks.v4 import pairs as P
from benchmarks.v4 import runs as R
from stepreg import engine

torch.set_num_threads(1)

MINI = dataclasses.replace(
    D.TINY, name="test", crop=(32, 64), train_iters=2, valid_iters=2, pairs=("tsukuba",), pretrain_steps=2,
    estimator_steps=2, estimator_scenes=4, target_scenes=4, finetune_steps=4, eval_at=(2, 4), eval_scenes=1,
    ckpt_every=2, loss_window=1, study_seeds=(100,), real_width=32)

# (name, width, height, lowest, highest disparity, valid share) as benchmarks/data/real_pairs/README.md states
PAIRS = [("tsukuba", 384, 288, 5.0, 14.0, 0.793), ("venus", 434, 383, 3.0, 19.75, 1.0),
         ("teddy", 450, 375, 12.5, 52.75, 0.980), ("art", 695, 555, 36.5, 112.0, 0.998),
         ("books", 695, 555, 4.5, 110.5, 0.995), ("moebius", 695, 555, 32.0, 109.0, 0.993),
         ("aloe", 641, 555, 21.5, 105.5, 0.969), ("plastic", 635, 555, 11.5, 98.0, 0.998)]


@pytest.mark.parametrize("name,w,h,lo,hi,share", PAIRS)
def test_real_pairs_read_as_their_sources_state(name, w, h, lo, hi, share):
    item = P.read_pair(name)
    assert item["left"].shape == item["right"].shape == (3, h, w) and item["disp"].shape == (1, h, w)
    assert item["left"].dtype == torch.float32 and 0 <= float(item["left"].min()) and float(item["left"].max()) <= 255
    d, v = item["disp"][item["valid"]], item["valid"]
    assert float(d.min()) == lo and float(d.max()) == hi
    assert float(v.float().mean()) == pytest.approx(share, abs=6e-4)
    assert torch.all(item["disp"][~v] == 0) and torch.all((d * 16) == torch.round(d * 16))  # multiples of 1/16 px


def test_real_pairs_ground_truth_is_the_left_views():
    """The warp check of the sources' notes: left(x) matches right(x - d) better at d than at 0 or 2d."""
    for name in ("venus", "books"):
        item = P.read_pair(name)
        gray = lambda img: img.mean(0)  # noqa: E731
        left, right, d, v = gray(item["left"]), gray(item["right"]), item["disp"][0], item["valid"][0]
        xs = torch.arange(left.shape[1]).float()[None].expand_as(left)

        def err(k: float) -> float:
            x = xs - k * d
            ok = v & (x >= 0)
            x0 = x.clamp(0, left.shape[1] - 2).floor().long()
            frac = (x - x0).clamp(0, 1)
            warped = right.gather(1, x0) * (1 - frac) + right.gather(1, x0 + 1) * frac
            return float((left - warped).abs()[ok].mean())

        assert err(1.0) < 0.5 * min(err(0.0), err(2.0))


def test_run_list_of_the_registered_design():
    d = D.FULL
    assert set(d.tune_seeds).isdisjoint(d.study_seeds) and len(d.study_seeds) == 8
    assert d.study_seeds == d.v3_seeds  # Part 2 fine-tunes the v3 main models of the same seeds
    tuning = D.tuning_runs(d)
    assert len(tuning) == len(d.tune_seeds) * len(D.MAIN_ARMS) * len(d.grid_lr) == 12
    sel = {"sparse": {"lr": 1e-4}, "edge": {"lr": 3e-4}}
    main = D.main_runs(d, sel)
    assert [r.arm for r in main[:2]] == ["sparse", "edge"] and len(main) == 16
    assert all(r.lr == sel[r.arm]["lr"] for r in main)
    sec = D.secondary_runs(d, sel)
    assert len(sec) == 8 and all(r.lr == 3e-4 and D.edge_t(r.arm) == 0.25 for r in sec)
    assert D.edge_t("sparse") is None and D.edge_t("edge") == 1.0
    folders = [r.folder for r in R.plan(d, R.RESULTS / "does-not-exist")]
    assert len(folders) == len(set(folders)) == 22 + 12 + 12


def _fake_tuning(tmp_path, d, ratios):
    for run in D.tuning_runs(d):
        r = ratios[(run.arm, run.lr, run.seed)]
        R.write_json(tmp_path / run.folder / "result.json",
                     {"final": {"target": {"ratio": r}}, "failed": not (math.isfinite(r) and r < 1)})


def test_selection_rule_fails_ties_and_order(tmp_path):
    d = dataclasses.replace(D.FULL, tune_seeds=(50, 51), grid_lr=(1e-4, 3e-4, 1e-3))
    ratios = {}
    for seed in (50, 51):
        ratios.update({("sparse", 1e-4, seed): 0.50, ("sparse", 3e-4, seed): 0.497, ("sparse", 1e-3, seed): 0.40})
        ratios.update({("edge", 1e-4, seed): 0.60, ("edge", 3e-4, seed): 0.55, ("edge", 1e-3, seed): 0.70})
    ratios[("sparse", 1e-3, 51)] = 1.2  # a failed seed rules the best mean out
    _fake_tuning(tmp_path, d, ratios)
    out = R.select(d, tmp_path)
    assert out["arms"]["sparse"]["lr"] == 1e-4 and out["arms"]["sparse"]["tied"] == [1e-4, 3e-4]
    assert out["arms"]["edge"]["lr"] == 3e-4 and out["arms"]["edge"]["tied"] == [3e-4]
    (tmp_path / "tuning" / "edge" / "lr0.001" / "seed51" / "result.json").unlink()
    assert R.select(d, tmp_path) is None


def test_budget_rule_counts_every_unfinished_run_ahead(tmp_path):
    d = dataclasses.replace(D.FULL, budget_cpu_hours=1.0)
    sel = {"sparse": {"lr": 1e-4}, "edge": {"lr": 3e-4}}
    R.write_json(tmp_path / R.SELECTION, {"arms": sel})
    for run in D.tuning_runs(d):
        R.write_json(tmp_path / run.folder / "result.json", {"cpu_seconds": 100.0, "final": {}, "failed": False})
    first = D.secondary_runs(d, sel)[0]
    check = R.within_budget(d, first, tmp_path)
    ahead = [r for r in R.plan(d, tmp_path)][: R.plan(d, tmp_path).index(first) + 1]
    want = sum(R.projected_seconds(d, r, tmp_path) for r in ahead if not R.done(tmp_path, r))
    assert check["spent_s"] == pytest.approx(1200.0) and check["projected_s"] == pytest.approx(want)
    assert check["fits"] is False  # 16 main runs alone are over an hour at the planned speed
    assert R.within_budget(dataclasses.replace(d, budget_cpu_hours=100.0), first, tmp_path)["fits"] is True


def _worker(results, scratch, queue):
    queue.put(R.work(MINI, results, scratch, poll=0.2, say=lambda _: None))


@pytest.fixture(scope="module")
def mini_study(tmp_path_factory):
    """The whole miniature with two worker processes at once."""
    root = tmp_path_factory.mktemp("v4")
    results, scratch = root / "results", root / "scratch"
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    workers = [ctx.Process(target=_worker, args=(results, scratch, queue)) for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(timeout=600)
    assert all(w.exitcode == 0 for w in workers)
    return MINI, results, scratch, [queue.get(timeout=5) for _ in workers]


def test_miniature_runs_every_run_once(mini_study):
    d, results, scratch, done = mini_study
    plan = R.plan(d, results)
    assert all(R.done(results, r) for r in plan) and sum(done) == len(plan)
    sel = json.loads((results / R.SELECTION).read_text())
    assert set(sel["arms"]) == {"sparse", "edge"}
    for run in plan:
        rec = json.loads((results / run.folder / "result.json").read_text())
        assert rec["commit"] and rec["torch"] == torch.__version__
        if run.stage == "score":  # the miniature never scores a committed v3 model
            assert "results/v3" not in rec["model"] and set(rec["pairs"]) == {"tsukuba", "motorcycle"}
            assert rec["summary"]["ratio"] == rec["pairs"]["tsukuba"]["ratio"]


def test_miniature_arms_share_start_mask_and_stream(mini_study):
    d, results, _, _ = mini_study
    a, b = (json.loads((results / f"{arm}/seed100/result.json").read_text()) for arm in ("sparse", "edge"))
    assert a["start_digest"] == b["start_digest"] and a["sparse_density"] == b["sparse_density"] < 0.75
    assert a["train_config"]["use_edges"] is False and b["train_config"]["use_edges"] is True
    assert b["train_config"]["edge_t"] == 1.0 and a["digest"] != b["digest"]
    assert [p["step"] for p in a["points"]] == list(d.eval_at) and "real" in a["final"] and "pairs" in a["final"]
    loaded = engine.load_model(results / "edge/seed100/model.pt")  # examples/predict.py --checkpoint reads it
    assert loaded.name == "raft_stereo" and loaded.saved_config["edge_t"] == 1.0
    labels = json.loads((results / "labels/seed100/result.json").read_text())
    assert {"precision", "recall", "f1"} <= set(labels["target_quality"]) and "real" in labels["pretrained"]


def test_fine_tuning_resumes_with_the_same_numbers(mini_study, tmp_path):
    d, results, scratch, _ = mini_study
    run = D.Run("main", 100, "edge", json.loads((results / R.SELECTION).read_text())["arms"]["edge"]["lr"])
    # a fresh copy of the inputs: the labels from the committed estimator (scratch gone), then a kill
    other = tmp_path / "results"
    for sub in ("pretrain", "labels"):
        shutil.copytree(results / sub, other / sub)
    assert R.finetune_run(d, run, other, tmp_path / "scratch", stop_after=2) is None
    assert not (other / run.folder / "result.json").exists()
    resumed = R.finetune_run(d, run, other, tmp_path / "scratch")
    whole = json.loads((results / run.folder / "result.json").read_text())
    assert resumed["digest"] == whole["digest"] and [s["from_step"] for s in resumed["sessions"]] == [0, 2]
    assert resumed["final"]["target"] == whole["final"]["target"]
    assert np.isfinite(resumed["final"]["real"]["ratio"])


def test_miniature_report_says_what_part_two_means(mini_study):
    from benchmarks.v4 import report as P

    d, results, _, _ = mini_study
    text = P.build(d, results)
    meaning = text.split("## What it means", 1)[1]
    assert "the plan's primary arm" in meaning and "by PLAN.md's rule, " in meaning and "On 1 real Middlebury pairs" in meaning
    assert "Fine-tuning itself (descriptive" in meaning and "The authors' t = 0.25 (secondary)" in meaning
    assert P.span([{"mean": 0.1}, {"mean": -0.02}]) == "-0.020 to +0.100" and P.span([{"mean": 0.1}]) == "+0.100"
    hit = {"name": "x", "digits": 3, "holm": 0.01, "stat": {"mean": -0.5, "lo": -0.9, "hi": -0.1}}
    assert P.significant([hit, {**hit, "holm": 0.2}, {**hit, "holm": None}]) == ["x -0.500 [-0.900, -0.100] (Holm p 0.0100)"]
