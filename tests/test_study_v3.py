"""benchmarks/v3 (issue 19's study): the Student-t and Holm statistics against table values, and
a miniature study end to end (tuning, automatic selection, main runs with a kill and a resume
that give the same numbers, the DAPE input arm, the budget rule, sync). Seconds, 32x64 scenes."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from benchmarks.v3 import compare as C
from benchmarks.v3 import design as D
from benchmarks.v3 import reading as W
from benchmarks.v3 import runs as R
from benchmarks.v3 import stats as S

torch.set_num_threads(1)

MINI = dataclasses.replace(
    D.TINY, name="test", crop=(32, 64), train_iters=2, valid_iters=2, grid_lr=(2e-3, 3e-3), grid_warmup=(0.25,),
    tune_seeds=(50,), tune_steps=2, study_seeds=(100,), study_steps=4, eval_at=(2, 4), eval_scenes=1,
    secondary_seeds=(100,), dape_seeds=(100,), estimator_steps=2, estimator_scenes=4, dape_target_samples=2,
    ckpt_every=2, loss_window=1, train_samples=64)


# --------------------------------------------------------------------------- statistics
def test_paired_t_and_holm():
    r = S.paired_t([1.0, 2.0, 3.0, 4.5], [0.5, 1.8, 2.1, 4.0])
    diff = [0.5, 0.2, 0.9, 0.5]
    mean, sd = sum(diff) / 4, (sum((x - sum(diff) / 4) ** 2 for x in diff) / 3) ** 0.5
    assert r["n"] == 4 and r["mean"] == pytest.approx(mean) and r["std"] == pytest.approx(sd)
    half = 3.182446305284263 * sd / 2  # t_0.975 with 3 degrees of freedom
    assert (r["lo"], r["hi"]) == pytest.approx((mean - half, mean + half))
    t = mean / (sd / 2)
    p3 = 1 - 2 / math.pi * (math.atan(t / math.sqrt(3)) + math.sqrt(3) * t / (3 + t * t))  # two-sided, df 3
    assert r["p"] == pytest.approx(p3, rel=1e-9)
    assert S.paired_t([1.0], [0.0])["p"] is None and S.paired_t([1.0, 2.0], [0.0, 1.0])["p"] is None
    assert S.holm([0.01, 0.04, 0.03, None]) == pytest.approx([0.03, 0.06, 0.06, None])
    assert S.holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])


# --------------------------------------------------------------------------- the study in miniature
def test_run_list_of_the_registered_design():
    d = D.FULL
    tuning = D.tuning_runs(d)
    assert len(tuning) == 2 * 3 * 2 * 2 and len({r.folder for r in tuning}) == len(tuning)
    assert set(d.tune_seeds).isdisjoint(d.study_seeds) and len(d.study_seeds) >= 8 and d.study_steps >= 3000
    assert d.tune_scene_seed != d.study_scene_seed and d.eval_at[-1] == d.study_steps
    sel = {"baseline": {"lr": 1e-3, "warmup": 0.1}, "ros_dcb": {"lr": 2e-3, "warmup": 0.25}}
    main = D.main_runs(d, sel)
    assert [r.arm for r in main[:4]] == ["baseline", "ros_dcb"] * 2 and main[0].seed == main[1].seed
    sec = D.secondary_runs(d, sel)
    assert [r.arm for r in sec] == ["ros_target"] * 3 + ["sru"] * 3 and (sec[0].lr, sec[-1].lr) == (1e-3, 2e-3)
    assert D.Run("tuning", "baseline", 50, 400, 1e-3, 0.1).folder == "tuning/baseline/lr0.001_w0.1/seed50"


def _numbers(result):
    return json.dumps({k: result[k] for k in ("points", "final", "digest")}, sort_keys=True)


def test_miniature_study_end_to_end(tmp_path):
    results, scratch = tmp_path / "results", tmp_path / "scratch"
    # one main run killed after its first checkpoint, then resumed: the same numbers as uninterrupted
    run = D.Run("main", "ros_dcb", 7, 4, 2e-3, 0.25)
    assert R.train_run(MINI, run, results, scratch, stop_after=2) is None
    assert not (results / run.folder / "result.json").exists()
    assert len((results / run.folder / "log.jsonl").read_text().splitlines()) >= 2  # the log so far
    resumed = R.train_run(MINI, run, results, scratch)
    assert [s["from_step"] for s in resumed["sessions"]] == [0, 2]
    whole = R.train_run(MINI, run, tmp_path / "again", tmp_path / "again_scratch")
    assert _numbers(resumed) == _numbers(whole)
    log = [json.loads(x) for x in (results / run.folder / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "eval" in r] == [2, 4] and [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]

    # the model file is a stepreg checkpoint the programs read (fp16 weights, cast back on load)
    loaded = R.engine.load_model(results / run.folder / "model.pt")
    assert loaded.saved_config["objective"] == "ros_dcb" and loaded.saved_config["scene_width"] == 128.0
    assert next(loaded.model.parameters()).dtype == torch.float32

    # the whole miniature study: tuning, selection, main, DAPE, secondary (budget permitting)
    ran = R.study(MINI, results, scratch)
    sel = json.loads((results / R.SELECTION).read_text())
    assert set(sel["arms"]) == {"baseline", "ros_dcb"}
    for arm, rec in sel["arms"].items():
        assert rec["setting"] in {row["setting"] for row in rec["grid"]} and len(rec["grid"]) == 2
    rows = R.status(MINI, results, scratch)
    assert all(r["state"] == "done" for r in rows) and ran == len(rows) == 4 + 2 + 2 + 2
    main = json.loads((results / "baseline/seed100/result.json").read_text())
    assert main["lr"] == sel["arms"]["baseline"]["lr"] and set(main["final"]) == set(MINI.study_sets)
    assert {"epe", "ratio", "bad2", "bad3"} <= set(main["final"]["target"])
    tune = json.loads((results / D.tuning_runs(MINI)[0].folder / "result.json").read_text())
    assert tune["evaluation"]["scene_seed"] == MINI.tune_scene_seed != main["evaluation"]["scene_seed"]
    dape = json.loads((results / "dape/rgb/seed100/result.json").read_text())
    assert {"precision", "recall", "f1"} <= set(dape["target_quality"])
    assert R.engine.models.load_estimator(results / "dape/rgb/seed100/estimator.pt").inputs == "rgb"
    assert R.study(MINI, results, scratch) == 0  # everything done: nothing reruns

    # the budget rule cuts secondary runs that would not fit
    tight = dataclasses.replace(MINI, budget_cpu_hours=1e-6, secondary_seeds=(100, 101))
    assert R.study(tight, results, scratch) == 0
    assert json.loads((results / R.BUDGET).read_text())["cut"][0]["run"] == "ros_target/seed101"
    assert not (results / "sru/seed101").exists()

    # the report, from the JSONs alone
    from benchmarks.v3 import report as P

    text = P.write_report(MINI, results).read_text()
    assert "**Status: complete**" in text and "**Decision (PLAN.md's rule)**" in text and "Family D" in text
    primary = C.training_test(C.load(results), "p", "ros_dcb", "baseline", MINI.study_seeds, MINI.study_steps,
                              "target", "ratio")
    assert primary["stat"]["n"] == 1 and f"{primary['rows'][0][1]:.3f}" in text

    # the exploratory look at the errors: every main run, its EPE the logged one, in the report
    from benchmarks.v3 import tails

    rec = json.loads(tails.write(MINI, results).read_text())
    assert set(rec["runs"]) == {"baseline/seed100", "ros_dcb/seed100"}
    for row in rec["runs"].values():
        assert set(row) == set(rec["sets"]) == {"target", "in_domain", "target@4"}
        assert row["target"]["epe"] == pytest.approx(row["target"]["logged_epe"], rel=tails.EPE_TOLERANCE)
        assert row["target"]["p50"] <= row["target"]["p90"] <= row["target"]["p99"]
    assert "## Exploratory, not in the plan" in P.write_report(MINI, results).read_text()
    bad = results / "baseline/seed100/result.json"
    logged = json.loads(bad.read_text())
    logged["points"][-1]["metrics"]["target"]["epe"] *= 1.5  # as if model.pt were another model
    bad.write_text(json.dumps(logged))
    with pytest.raises(RuntimeError, match="baseline/seed100 on target"):
        tails.compute(MINI, results)
    logged["points"][-1]["metrics"]["target"]["epe"] /= 1.5
    bad.write_text(json.dumps(logged))

    # sync copies finished runs only
    (scratch / "partial").mkdir()
    dest = tmp_path / "checkout" / "benchmarks" / "results" / "v3"
    written = R.sync(results, dest)
    assert (dest / "ros_dcb/seed100/model.pt").exists() and (dest / R.SELECTION).exists()
    assert not R.sync(results, dest) and written


def test_selection_rule(tmp_path):
    """Lowest mean in-domain ratio without a failed seed; ties within 0.005 go to photo-val."""
    d = dataclasses.replace(MINI, grid_lr=(1e-3, 2e-3, 3e-3), tune_seeds=(50, 51))
    values = {1e-3: ([0.60, 0.62], [0.7, 0.7]), 2e-3: ([0.50, 1.20], [0.5, 0.5]), 3e-3: ([0.613, 0.61], [0.6, 0.6])}
    for run in D.tuning_runs(d):
        ind, photo = values[run.lr]
        k = d.tune_seeds.index(run.seed)
        rec = {"final": {"in_domain": {"ratio": ind[k]}, "photo_val": {"ratio": photo[k]}}, "failed": ind[k] >= 1}
        path = tmp_path / run.folder / "result.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(rec))
    sel = R.select(d, tmp_path)
    for arm in D.MAIN_ARMS:  # 2e-3 failed a seed; 1e-3 (0.610) and 3e-3 (0.6115) tie: 3e-3 has the lower photo-val
        assert sel["arms"][arm]["lr"] == 3e-3 and sel["arms"][arm]["tied"] == ["lr0.001_w0.25", "lr0.003_w0.25"]
    assert math.isinf(max(r["mean_in_domain"] for r in sel["arms"]["baseline"]["grid"])) is False


def test_claims_md_keeps_the_audit_and_says_where_its_code_is():
    """benchmarks/results/CLAIMS.md was generated at tag studies-v2 (benchmarks/claims.py left main
    with the studies it reads); it keeps the audit's numbers and names the tag."""
    from pathlib import Path

    text = (Path(R.ROOT) / "benchmarks" / "results" / "CLAIMS.md").read_text()
    assert "studies-v2" in text and "0 of the nine survive Holm's correction" in text
    assert "0.027–0.109" in text and "-0.006 ± 0.041" in text and "-14.5 %" in text


def test_decision_rule_of_the_plan():
    from benchmarks.v3.compare import decide

    def iv(lo, hi):
        return {"lo": lo, "hi": hi}

    assert decide(iv(-0.05, -0.02)).startswith("**the claim holds here**") and "less than" not in decide(iv(-0.05, -0.02))
    assert "but by less than 0.015" in decide(iv(-0.010, -0.002))
    assert decide(iv(0.01, 0.03)).startswith("**the opposite holds here**")
    assert decide(iv(-0.012, 0.014)).startswith("**no effect**")
    assert decide(iv(-0.03, 0.01)).startswith("**inconclusive**")
    assert decide(iv(None, None)).startswith("no interval")


def _final(d, **metrics):
    """A training run's result with one evaluation point, the final step: ``metrics`` by set."""
    return {"points": [{"step": d.study_steps, "metrics": metrics}]}


def test_outcome_lines_state_the_decision_only_when_every_pair_is_in():
    d = D.FULL

    def rec(target, motorcycle_bad2):
        return _final(d, target={"ratio": target}, motorcycle={"bad2": motorcycle_bad2})

    res = {}
    for i, seed in enumerate(d.study_seeds):  # ros_dcb lower by 0.05 ± 0.01; Motorcycle bad-2 lower by ~8 points
        res[f"baseline/seed{seed}"] = rec(0.60, 30.0)
        res[f"ros_dcb/seed{seed}"] = rec(0.55 + 0.002 * (i % 3 - 1), 22.0 + 0.1 * (i % 2))
    final = W.outcome(d, res, True)
    assert final[0].startswith("* Primary endpoint (final)") and "**the claim holds here**" in final[0]
    assert "Δ = -0.050" in final[0] and f"({len(d.study_seeds)} pairs)" in final[0]
    assert any(line.startswith("* Family M") and "Motorcycle: bad-2 (%) Δ = -7.95" in line for line in final)
    partial = W.outcome(d, {k: v for k, v in res.items() if not k.endswith(f"seed{d.study_seeds[-1]}")}, False)
    assert f"provisional, {len(d.study_seeds) - 1} of {len(d.study_seeds)} pairs" in partial[0]
    assert "not made yet (it would read **the claim holds here**" in partial[0]
    assert W.outcome(d, {}, False) == ["No pair of the main comparison has finished yet."]
    reading = W.secondary_reading(d, res)[0]
    assert "(1 of 9)" in reading and "lower with ROS + DCB: Motorcycle: bad-2 (%)." in reading and "higher" not in reading
    assert "survives" in W.secondary_reading(d, {k: v for k, v in res.items() if k.startswith("baseline")})[0]
    epe = {"in_domain": {"epe": 0.9}}
    done = {"a": {"stage": "main", "points": [{"step": d.eval_at[-2], "metrics": {"in_domain": {"epe": 0.92}}},
                                               {"step": d.study_steps, "metrics": epe}]},
            "b": {"stage": "main", "points": [{"step": d.eval_at[-2], "metrics": {"in_domain": {"epe": 2.0}}},
                                               {"step": d.study_steps, "metrics": {"in_domain": {"epe": 1.5}}}]}}
    for rec_ in done.values():
        rec_["settings"] = {"config": "tiny"}
    line = W.scale_line(d, done)
    assert "1 of 2 met the project's convergence rule" in line and "in-domain EPE 0.9–1.5 px" in line
    assert "265k-parameter RAFT-Stereos" in line and "neither confirms nor contradicts the paper" in line
    assert "still improving 2%–25% between steps 2,000 and 3,000" in line


def test_the_reading_says_where_an_inconclusive_interval_lies():
    assert "lean against ROS + DCB" in W.direction_line({"lo": -0.005, "hi": 0.103})
    assert "towards ROS + DCB" in W.direction_line({"lo": -0.103, "hi": 0.005})
    assert "neither way" in W.direction_line({"lo": -0.05, "hi": 0.05})
    assert W.direction_line({"lo": 0.01, "hi": 0.1}) == "" and W.direction_line({"lo": None, "hi": None}) == ""


def _signed_rank_null(n):
    """P(T+ = t) under the null, by listing all 2^n sign patterns (the slow reference)."""
    import itertools
    counts = {}
    for signs in itertools.product((0, 1), repeat=n):
        t = sum(r for r, s in zip(range(1, n + 1), signs) if s)
        counts[t] = counts.get(t, 0) + 1
    return {t: c / 2 ** n for t, c in counts.items()}


@pytest.mark.parametrize("diffs", [[0.1, 0.05, 0.02, -0.01, 0.08, 0.04, 0.03, 0.06],
                                   [-0.3, 0.2, 0.01, -0.05, 0.4, -0.2, 0.11, 0.07, -0.02, 0.5]])
def test_the_sensitivity_checks_equal_their_definitions(diffs):
    from scipy import stats as sps

    from benchmarks.v3.stats import sensitivity

    v = sensitivity(diffs)
    n = len(diffs)
    walsh = sorted((diffs[i] + diffs[j]) / 2 for i in range(n) for j in range(i, n))
    assert v["hl"] == pytest.approx(float(np.median(walsh)))
    null = _signed_rank_null(n)
    cdf = lambda k: sum(p for t, p in null.items() if t <= k)  # noqa: E731
    k = max(k for k in range(0, len(walsh)) if cdf(k - 1) <= 0.025)  # P(T+ <= k - 1) <= alpha / 2
    assert (v["hl_lo"], v["hl_hi"]) == (walsh[k - 1], walsh[len(walsh) - k])
    positive = sum(x > 0 for x in diffs)
    assert v["positive"] == positive and v["sign_p"] == pytest.approx(sps.binomtest(positive, n).pvalue)
    t_plus = sum(r for r, x in zip(sps.rankdata(np.abs(diffs)), diffs) if x > 0)
    tail = min(cdf(t_plus), 1 - cdf(t_plus - 1))
    assert v["wilcoxon"] == pytest.approx(min(1.0, 2 * tail))
    assert v["boot_lo"] < np.mean(diffs) < v["boot_hi"]
    line = W.sensitivity_line({"rows": [(i, 1.0 + x, 1.0) for i, x in enumerate(diffs)]})
    assert line.startswith("Post hoc (not in PLAN.md)") and f"sign test {positive} of {n} above 0" in line


def test_which_worker_ran_a_run_is_read_from_the_two_logs(tmp_path):
    from benchmarks.v3 import report as P

    (tmp_path / "logs").mkdir()
    (tmp_path / "logs/runner.log").write_text("selection written: x\n[baseline/seed100] started (baseline)\n"
                                             "[baseline/seed100] step 360 | in_domain 0.7\n[ros_dcb/seed101] started\n")
    (tmp_path / "logs/second_worker.log").write_text("second worker: ros_dcb/seed107 (runner at baseline/seed100)\n"
                                                    "[ros_dcb/seed107] started\n  [dape/rgb/seed100] step 50/1200 | loss 1\n"
                                                    "[ros_dcb/seed101] resumed at step 200\n")
    assert P.workers(tmp_path) == {"baseline/seed100": "runner", "ros_dcb/seed107": "second worker",
                                   "dape/rgb/seed100": "second worker", "ros_dcb/seed101": "both"}
    assert P.workers(tmp_path / "nothing") == {}


def test_what_it_means_says_which_side_an_inconclusive_interval_rules_out():
    from benchmarks.v3.reading import meaning

    def primary(lo, hi, mean):
        return {"stat": {"lo": lo, "hi": hi, "mean": mean}}

    harm_open = meaning(primary(-0.005, 0.103, 0.049), True)[0]
    assert "did not generalise better" in harm_open and "larger than 0.005" in harm_open and "up to 0.103" in harm_open
    gain_open = meaning(primary(-0.090, 0.010, -0.040), True)[0]
    assert "worse on the shifted domain by more than 0.010" in gain_open and "up to 0.090" in gain_open
    assert "neither show" in meaning(primary(-0.05, 0.05, 0.0), True)[0]
    assert meaning(primary(-0.05, -0.02, -0.03), True)[0].startswith("With the tiny RAFT-Stereo")
    assert meaning(primary(-0.005, 0.103, 0.049), False)[0].startswith("Not yet")


def test_dape_reading_waits_for_every_seed_and_names_the_better_input():
    d = D.FULL

    def q(p, r):
        return {"target_quality": {"precision": p, "recall": r, "f1": 2 * p * r / (p + r)}}

    res = {}
    for i, seed in enumerate(d.dape_seeds):
        res[f"dape/rgb_disp/seed{seed}"] = q(0.50 + 0.01 * i, 0.35 + 0.02 * i)
        res[f"dape/rgb/seed{seed}"] = q(0.78 + 0.005 * i, 0.60 + 0.021 * i)
    line = W.dape_reading(d, res)[0]
    assert "image-only estimator" in line and "recall at t = 0.25 +0.251 (Holm p" in line and "did not help" in line
    assert W.dape_reading(d, {k: v for k, v in res.items() if not k.endswith(f"seed{d.dape_seeds[-1]}")}) == []


def test_tail_statistics_against_a_slow_reference():
    from benchmarks.v3 import tails

    rng = torch.Generator().manual_seed(3)
    for _ in range(20):
        n = int(torch.randint(1, 400, (1,), generator=rng))
        errors = (torch.rand(n, generator=rng, dtype=torch.float64) ** 3 * 30).tolist()
        got = tails.summarise(errors, {"px/edge/epe": 1.0, "px/flat/epe": 2.0})
        ordered, total = sorted(errors), sum(errors)

        def pct(q):  # linear interpolation between the order statistics
            pos = q / 100 * (n - 1)
            lo = int(math.floor(pos))
            hi = min(lo + 1, n - 1)
            return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)

        body = [e for e in errors if e <= 3]
        want = {"epe": total / n, "p50": pct(50), "p90": pct(90), "p99": pct(99),
                "share_gt3": sum(e for e in errors if e > 3) / total,
                "share_gt10": sum(e for e in errors if e > 10) / total,
                "frac_gt10": 100 * sum(e > 10 for e in errors) / n, "edge_epe": 1.0, "flat_epe": 2.0, "pixels": n}
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
        assert (math.isnan(got["body_epe"]) if not body else got["body_epe"] == pytest.approx(sum(body) / len(body)))


def test_arms_reading_gives_each_increment_once_every_secondary_seed_is_in():
    d = D.FULL

    def rec(target, in_domain):
        return _final(d, target={"ratio": target}, in_domain={"ratio": in_domain})

    res = {}
    for i, seed in enumerate(d.secondary_seeds):  # the SRU lower by 0.100 on the shifted domain; the rest noise
        wobble = 0.01 * (i - 1) * (-1) ** i
        res[f"baseline/seed{seed}"] = rec(0.60, 0.40)
        res[f"ros_target/seed{seed}"] = rec(0.60 + wobble, 0.40 - wobble)
        res[f"ros_dcb/seed{seed}"] = rec(0.60 + 2 * wobble, 0.40)
        res[f"sru/seed{seed}"] = rec(0.50 + 2 * wobble + 0.001 * i, 0.40 + wobble)
    line = W.arms_reading(d, res)[0]
    assert line.startswith(f"The secondary arms ({len(d.secondary_seeds)} seeds")
    for title in W.INCREMENTS.values():
        assert title in line
    assert "the SRU's own increment (sru − ros_dcb): shifted domain ratio Δ = -0.099" in line
    for arm, sru, lr in (("baseline", False, 2e-3), ("ros_target", False, 2e-3), ("ros_dcb", False, 3e-3), ("sru", True, 3e-3)):
        for key in [k for k in res if k.startswith(arm + "/")]:
            res[key].update(arm=arm, stage="secondary", sru=sru, lr=lr,
                            objective_config={"h": 0.5 if arm in ("ros_dcb", "sru") else None, "segment": arm != "baseline"})
    named = W.arms_reading(d, res)[0]
    assert "ros_dcb over ros_target (DCB and the rest of the paper's preset) (which changes: h None → 0.5; " \
           "the learning rate (ros_dcb lr 0.003, ros_target lr 0.002))" in named
    assert "(sru − ros_dcb) (which changes: the SRU attached)" in named
    assert "Significant after Holm: sru − ros_dcb, shifted domain ratio (Holm p = " in line
    assert "ros_target − baseline" not in line.split("Significant after Holm")[1]
    flat = {k: (rec(0.6, 0.4) if not k.startswith("sru") else rec(0.6 + 0.01 * (int(k[-1]) - 1), 0.4)) for k in res}
    assert "None of the 6 survives Holm" in W.arms_reading(d, flat)[0]
    assert W.arms_reading(d, {k: v for k, v in res.items() if not k.endswith(f"seed{d.secondary_seeds[-1]}")}) == []
