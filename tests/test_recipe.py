"""benchmarks/recipe.py: the best-constant baseline and the summary of runs over seeds."""
from __future__ import annotations

import json

import pytest
import torch

from benchmarks import recipe


def test_the_best_constant_pools_the_counted_pixels_of_all_items():
    """recipe.py's ratios come from stepreg.engine.evaluate: one median over every item's pixels."""
    from stepreg.metrics import MetricAccumulator

    gts = [torch.tensor([[1.0, 2.0], [3.0, 100.0]]), torch.tensor([[5.0, 6.0]])]
    valids = [torch.tensor([[1, 1], [1, 0]]), torch.tensor([[1, 1]])]
    acc = MetricAccumulator(edge_threshold=None, constant_guess=True)
    for gt, valid in zip(gts, valids):
        acc.update(gt[None, None], gt[None, None], valid[None, None].bool())
    vals = torch.tensor([1.0, 2.0, 3.0, 5.0, 6.0])  # the invalid 100 is left out
    med = float(vals.median())  # 3
    assert acc.compute()["const/epe"] == pytest.approx(float((vals - med).abs().mean()))


def _run(folder, seed, lr, warmup, in_domain, photo_val, steps=360, planned=360):
    folder.mkdir(parents=True)
    args = {"lr": lr, "warmup": warmup, "batch_size": 4, "seed": seed, "out": str(folder), "eval_at": [0.5, 1.0],
            "steps": planned}
    (folder / "args.json").write_text(json.dumps(args))
    lines = [{"step": steps // 2, "in_domain": {"ratio": 9.0}, "photo_val": {"ratio": 9.0}},
             {"step": steps, "in_domain": {"ratio": in_domain}, "photo_val": {"ratio": photo_val}}]
    (folder / "log.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))


def test_summary_groups_runs_by_setting_over_seeds_and_names_failures(tmp_path):
    _run(tmp_path / "a0", 0, 2e-3, 0.01, 0.5, 0.6)
    _run(tmp_path / "a1", 1, 2e-3, 0.01, 1.5, 1.4)
    _run(tmp_path / "b0", 0, 2e-3, 0.25, 0.6, 0.5)
    _run(tmp_path / "b1", 1, 2e-3, 0.25, 0.7, 0.7)
    (tmp_path / "empty").mkdir()  # no args.json / log.jsonl: skipped
    _run(tmp_path / "b2", 2, 2e-3, 0.25, 0.1, 0.1, steps=180)  # still running: its mid-run point is left out
    text = recipe.summarise(sorted(str(p) for p in tmp_path.iterdir()))
    rows = [r for r in text.splitlines() if r.startswith("| warmup")]
    assert len(rows) == 2  # lr and batch are the same everywhere: only the warm-up names a group
    a, b = rows
    assert a.startswith("| warmup 0.01 | 360 | 0: 0.500 / 1: 1.500 |")
    assert "1.000 ± 0.707" in a and a.endswith("| 1 |")  # mean ± sample std; seed 1 failed
    assert b.startswith("| warmup 0.25 | 360 | 0: 0.600 / 1: 0.700 |")
    assert "0.650 ± 0.071" in b and "0.600 ± 0.141" in b and b.endswith("| none |")
    assert text.endswith("Not finished (left out): b2")
    assert recipe.summarise([str(tmp_path / "empty")]) == "(no runs)"


def test_paired_differences_match_groups_on_every_other_setting_and_the_seed(tmp_path):
    for name, seed, obj, warmup, r in (("b0", 0, "baseline", 0.25, 0.60), ("b1", 1, "baseline", 0.25, 0.70),
                                       ("r0", 0, "ros_dcb", 0.25, 0.50), ("r1", 1, "ros_dcb", 0.25, 0.80),
                                       ("r2", 2, "ros_dcb", 0.25, 0.10),  # no baseline twin at seed 2
                                       ("x0", 0, "ros_dcb", 0.01, 0.40)):  # no baseline at warm-up 0.01
        _run(tmp_path / name, seed, 2e-3, warmup, r, r + 0.1)
        args = json.loads((tmp_path / name / "args.json").read_text())
        (tmp_path / name / "args.json").write_text(json.dumps({**args, "objective": obj}))
    text = recipe.summarise(sorted(str(p) for p in tmp_path.iterdir()), ("in_domain", "photo_val"),
                            ("objective", "baseline"))
    rows = [r for r in text.splitlines() if " − objective baseline" in r]
    assert len(rows) == 1, text
    row = rows[0]
    assert row.startswith("| objective ros_dcb, warmup 0.25 − objective baseline | 0, 1 |")
    # seed 0: 0.5 - 0.6 = -0.1; seed 1: 0.8 - 0.7 = +0.1 -> mean 0.000, std 0.141 (both sets alike)
    assert row.count("+0.000 ± 0.141") == 2
    none = recipe.summarise([str(tmp_path / "x0"), str(tmp_path / "r0")], ("in_domain",), ("objective", "sru"))
    assert "(no group has a objective sru twin)" in none
