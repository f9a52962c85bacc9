"""checkpoints/raft_stereo_tiny_synthetic.pt, the committed tiny RAFT-Stereo (docs/quickstart.md, "A
trained checkpoint"): it loads with its edge estimator and training scene width, has learned stereo on
held-out synthetic scenes, and works with predict.py and the pseudo-label tool as they are."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stepreg.data import SyntheticStereo, write_image
from stepreg.engine import load_model, predict

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints" / "raft_stereo_tiny_synthetic.pt"

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def loaded():
    return load_model(CKPT)


def test_the_checkpoint_is_small_and_knows_how_it_was_trained(loaded):
    assert CKPT.stat().st_size < 5 * 2 ** 20
    assert (loaded.name, loaded.preset, loaded.sru) == ("raft_stereo", "tiny", False)
    assert loaded.estimator is not None
    assert loaded.saved_config["scene_width"] == 256.0 and loaded.saved_config["objective"] == "ros_dcb"


def test_it_beats_the_best_constant_guess_on_held_out_scenes(loaded):
    # held-out source scenes (the evaluation seed offset), never seen in training
    data = SyntheticStereo.source_domain(6, seed=1_000_003)
    err, gts = [], []
    for i in range(len(data)):
        s = data[i]
        pred = predict(loaded.model, s["left"][None], s["right"][None], iters=16)[0, 0]
        err.append((pred - s["disp"][0]).abs().flatten())
        gts.append(s["disp"][0].flatten())
    gt = torch.cat(gts)
    const = float((gt - gt.median()).abs().mean())
    ratio = float(torch.cat(err).mean()) / const
    # 6 scenes here; the ratio over 32 is in benchmarks/results/release/eval_metrics.json (the docs
    # render it: docs/_generated/release.md); a model that learned nothing scores ~1
    assert ratio < 0.6, ratio


def test_predict_and_pseudo_labels_work_out_of_the_box(loaded, tmp_path):
    s = SyntheticStereo.target_domain(1, size=(64, 128), seed=5)[0]
    for view in ("left", "right"):
        write_image(tmp_path / f"p_{view}.png", s[view].permute(1, 2, 0).numpy())
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "predict.py"), "--checkpoint", str(CKPT), "--left",
                                    str(tmp_path / "p_left.png"), "--right", str(tmp_path / "p_right.png"),
                                    "--valid-iters", "4", "--out", str(tmp_path / "pred")],
                         capture_output=True, text=True, check=True)
    assert "at width 256" in out.stdout  # --width auto: the training scene width
    disp = np.load(tmp_path / "pred" / "p_left_disp.npy")
    assert disp.shape == (64, 128) and np.isfinite(disp).all()
    subprocess.run([sys.executable, "-m", "stepreg.cli.pseudo_labels", "--checkpoint", str(CKPT), "--left",
                              str(tmp_path / "p_left.png"), "--right", str(tmp_path / "p_right.png"), "--root",
                              str(tmp_path), "--out", str(tmp_path / "labels"), "--valid-iters", "4"],
                   capture_output=True, text=True, check=True)
    assert (tmp_path / "labels" / "p_left.png").is_file()
