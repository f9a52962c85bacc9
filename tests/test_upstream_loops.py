"""The converted upstream training loops of the docs (docs/plugin.md) are real: its ```diff blocks are
applied to miniatures of upstream's train_stereo.py (the same lines, indentation and
DataParallel, our tiny models standing in for upstream's classes) and the result
trains, with the SRU attached and upstream's metrics logged."""
from __future__ import annotations

import re
from pathlib import Path
from typing import List

import pytest
import torch

PAGE = (Path(__file__).resolve().parents[1] / "docs" / "plugin.md").read_text()
DIFFS = re.findall(r"```diff\n(.*?)```", PAGE, flags=re.S)

PRELUDE = '''
import argparse
import torch
import torch.nn as nn
import torch.nn.functional as F
from stepreg.adapters.raft_stereo import RAFTStereo as _RAFT, RAFTStereoConfig
from stepreg.adapters.igev_stereo import IGEVStereo as _IGEV, IGEVStereoConfig

def RAFTStereo(args):  # stands in for upstream's class (which takes args)
    return _RAFT(RAFTStereoConfig.tiny())

def IGEVStereo(args):
    return _IGEV(args if isinstance(args, IGEVStereoConfig) else IGEVStereoConfig.tiny())

def batch(positive):
    g = torch.Generator().manual_seed(0)
    image1 = torch.rand(2, 3, 64, 128, generator=g) * 255
    image2 = torch.roll(image1, -3, -1)
    disp = torch.full((2, 1, 64, 128), 3.0)
    valid = torch.ones(2, 64, 128)
    return image1, image2, (disp if positive else -disp), valid

def metrics_of(pred, gt, valid, max_disp):
    epe = (pred - gt).abs().squeeze(1)[valid > 0.5]
    return {"epe": epe.mean().item(), "1px": (epe < 1).float().mean().item()}
'''

RAFT_LOOP = '''
def sequence_loss(flow_preds, flow_gt, valid, loss_gamma=0.9, max_flow=700):
    loss = sum((p - flow_gt).abs().mean() for p in flow_preds)
    return loss, metrics_of(flow_preds[-1], flow_gt, valid, max_flow)

def train(args):
    model = nn.DataParallel(RAFTStereo(args))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()
    for step in range(2):
            image1, image2, flow, valid = batch(positive=False)
            flow_predictions = model(image1, image2, iters=args.train_iters)
            loss, metrics = sequence_loss(flow_predictions, flow, valid)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return model, optimizer, metrics
'''

IGEV_LOOP = '''
def sequence_loss(disp_preds, disp_init_pred, disp_gt, valid, loss_gamma=0.9, max_disp=192):
    loss = F.smooth_l1_loss(disp_init_pred, disp_gt) + sum((p - disp_gt).abs().mean() for p in disp_preds)
    return loss, metrics_of(disp_preds[-1], disp_gt, valid, max_disp)

def train(args):
    model = nn.DataParallel(IGEVStereo(args))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()
    for step in range(2):
            image1, image2, disp_gt, valid = batch(positive=True)
            disp_init_pred, disp_preds = model(image1, image2, iters=args.train_iters)
            loss, metrics = sequence_loss(disp_preds, disp_init_pred, disp_gt, valid, max_disp=args.max_disp)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return model, optimizer, metrics
'''


def apply_diff(script: str, diff: str) -> str:
    """Apply a docs diff (context lines ' ', removals '-', additions '+', '...' skips)."""
    lines: List[str] = script.split("\n")
    at = 0  # where the next '+' line goes
    for raw in diff.rstrip("\n").split("\n"):
        mark, text = raw[:1], raw[1:]
        if text.strip() == "..." or not raw:
            continue
        if mark in (" ", "-"):
            matches = [i for i in range(at, len(lines)) if lines[i].rstrip() == text.rstrip()]
            assert matches, f"the docs diff's line {text.strip()!r} is not in the upstream loop"
            i = matches[0]
            if mark == "-":
                del lines[i]
                at = i
            else:
                at = i + 1
        elif mark == "+":
            lines.insert(at, text)
            at += 1
    return "\n".join(lines)


def added_lines(diff: str) -> List[str]:
    return [line for line in diff.split("\n") if line.startswith("+")]


@pytest.mark.parametrize("which", ["raft", "igev"])
def test_readme_diff_converts_upstreams_loop(which):
    diff = next(d for d in DIFFS if ("RAFTStereo(args)" in d) == (which == "raft"))
    optional = [line for line in added_lines(diff) if "# optional" in line]
    assert len(added_lines(diff)) - len(optional) <= 3  # "<= 3 changed lines, each under 100 characters"
    assert all(len(line) - 1 < 100 for line in added_lines(diff) if line not in optional)
    loop = RAFT_LOOP if which == "raft" else IGEV_LOOP
    optional_fix = "from stepreg.adapters.igev_stereo import IGEVStereoConfig\n" if optional else ""
    converted = optional_fix + apply_diff(PRELUDE + loop, diff)
    assert converted != PRELUDE + loop
    namespace: dict = {}
    exec(compile(converted, f"converted {which} loop", "exec"), namespace)
    args = argparse_args(which)
    model, optimizer, metrics = namespace["train"](args)
    inner = model.module
    assert hasattr(inner, "sru")  # wrap(model, sru=True) attached SR-Stereo's SRU ...
    opt_params = {id(p) for g in optimizer.param_groups for p in g["params"]}
    assert {id(p) for p in inner.sru.parameters()} <= opt_params  # ... before the optimizer was built
    assert set(metrics) == {"epe", "1px", "3px", "5px"} and all(map(torch.isfinite, map(torch.as_tensor, metrics.values())))


def argparse_args(which: str):
    import argparse

    if which == "raft":
        return argparse.Namespace(train_iters=3)
    # upstream's IGEV argparse fields (a subset) as IGEVStereoConfig.from_args reads them, tiny widths kept
    from stepreg.adapters.igev_stereo import IGEVStereoConfig

    tiny = IGEVStereoConfig.tiny()
    return argparse.Namespace(train_iters=3, max_disp=tiny.max_disp, hidden_dims=list(tiny.hidden_dims),
                              n_gru_layers=3, corr_levels=2, corr_radius=4, n_downsample=2, mixed_precision=False,
                              corr_implementation="reg", **{k: getattr(tiny, k) for k in (
                                  "backbone_width", "stem_dims", "volume_groups", "cnet_dims", "motion_dims",
                                  "disp_head_dim", "mask_feat_dim", "spx_dim")})
