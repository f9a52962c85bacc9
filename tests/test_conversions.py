"""The conversions of docs/plugin.md are real: its two ```diff blocks are applied to files
written with upstream's structure (RAFT-Stereo's and IGEV-Stereo's ``train_stereo.py``:
their imports, the ``from evaluate_stereo import *`` that re-imports the model, the model
construction, the loop with ``model.cuda()``, ``GradScaler`` and the ``sequence_loss`` call
as upstream writes them; the text here is written from upstream's facts, not copied), and
the converted script trains two steps on CPU with SR-Stereo's objective and SRU.

Upstream's packages are stand-ins: ``core.raft_stereo.RAFTStereo`` is a RAFT-Stereo that is
not this package's class (its facts are measured, as for a user's checkout), and
``core.igev_stereo.IGEVStereo`` refuses to build, as upstream's does without timm and the
network: a conversion that still builds it fails here.
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import re
import runpy
import sys
import types
from pathlib import Path
from typing import List

import pytest
import torch

PAGE = (Path(__file__).resolve().parents[1] / "docs" / "plugin.md").read_text()
DIFFS = re.findall(r"```diff\n(.*?)```", PAGE, flags=re.S)

RAFT_CORE = '''
import torch
from stepreg.adapters.raft_stereo import RAFTStereo as _Ours, RAFTStereoConfig


class RAFTStereo(_Ours):
    """Stands in for upstream's class: built from args, not this package's own class."""

    def __init__(self, args):
        super().__init__(RAFTStereoConfig.tiny())
'''

IGEV_CORE = '''
class IGEVStereo:
    def __init__(self, args):
        raise RuntimeError("upstream IGEVStereo: timm could not download the backbone's weights (no network)")


def autocast(enabled=True):
    raise RuntimeError("upstream autocast")
'''

EVALUATE = '''
import torch
from core.{module} import {cls}


def count_parameters(model):
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def validate_things(model, iters=32):
    return {{}}


validate_sceneflow = validate_kitti = validate_things
'''

DATASETS = '''
import torch


def fetch_dataloader(args):
    """Two batches as upstream's loaders give them: (paths, image1, image2, gt, valid)."""
    g = torch.Generator().manual_seed(0)
    batches = []
    for _ in range(2):
        image1 = torch.rand(2, 3, 64, 128, generator=g) * 255
        image2 = torch.roll(image1, -3, -1)
        disp = torch.full((2, 1, 64, 128), 3.0)
        valid = torch.ones(2, 64, 128)
        batches.append((["a", "b"], image1, image2, {gt}, valid))
    return batches
'''

# The head, loss, optimizer, logger, loop and argparse of upstream's train_stereo.py, in its
# order and with its names; {model}, {loss_def}, {unpack}, {call}, {extra_args} differ per family.
TRAIN = '''from __future__ import print_function, division

import argparse
import logging
import numpy as np
from pathlib import Path
from tqdm import tqdm

from torch.utils.tensorboard import SummaryWriter
import torch
import torch.nn as nn
import torch.optim as optim
from core.{module} import {cls}

from evaluate_stereo import *
import core.stereo_datasets as datasets
import torch.nn.functional as F

try:
    from torch.cuda.amp import GradScaler
except:
    class GradScaler:
        def __init__(self):
            pass


{loss_def}


def fetch_optimizer(args, model):
    optimizer = optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.wdecay, eps=1e-8)
    scheduler = optim.lr_scheduler.OneCycleLR(optimizer, args.lr, args.num_steps+100,
            pct_start=0.01, cycle_momentum=False, anneal_strategy='linear')
    return optimizer, scheduler


class Logger:
    def __init__(self, model, scheduler):
        self.model, self.scheduler, self.total_steps, self.running_loss = model, scheduler, 0, {{}}
        self.writer = SummaryWriter(log_dir='runs')

    def push(self, metrics):
        self.total_steps += 1
        for key in metrics:
            self.running_loss[key] = self.running_loss.get(key, 0.0) + metrics[key]

    def close(self):
        self.writer.close()


def train(args):

    model = nn.DataParallel({cls}(args))
    print("Parameter Count: %d" % count_parameters(model))

    train_loader = datasets.fetch_dataloader(args)
    optimizer, scheduler = fetch_optimizer(args, model)
    total_steps = 0
    logger = Logger(model, scheduler)

    model.cuda()
    model.train()
    model.module.freeze_bn() # We keep BatchNorm frozen

    scaler = GradScaler(enabled=args.mixed_precision)

    should_keep_training = True
    global_batch_num = 0
    while should_keep_training:

        for i_batch, (_, *data_blob) in enumerate(tqdm(train_loader)):
            optimizer.zero_grad()
            {unpack} = [x.cuda() for x in data_blob]

            assert model.training
            {call}
            assert model.training

            {loss_call}
            logger.writer.add_scalar("live_loss", loss.item(), global_batch_num)
            global_batch_num += 1
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)

            scaler.step(optimizer)
            scheduler.step()
            scaler.update()

            logger.push(metrics)

            total_steps += 1

            if total_steps > args.num_steps:
                should_keep_training = False
                break

    print("FINISHED TRAINING")
    logger.close()
    PATH = 'checkpoints/%s.pth' % args.name
    torch.save(model.state_dict(), PATH)

    return PATH


if __name__ == '__main__':
    parser = argparse.ArgumentParser()
    parser.add_argument('--name', default='{name}', help="name your experiment")
    parser.add_argument('--restore_ckpt', help="restore checkpoint")
    parser.add_argument('--mixed_precision', action='store_true', help='use mixed precision')
    parser.add_argument('--batch_size', type=int, default=6)
    parser.add_argument('--lr', type=float, default=0.0002)
    parser.add_argument('--num_steps', type=int, default=100000)
    parser.add_argument('--train_iters', type=int, default=16)
    parser.add_argument('--wdecay', type=float, default=.00001)
    parser.add_argument('--valid_iters', type=int, default=32)
    parser.add_argument('--corr_implementation', choices=["reg", "alt", "reg_cuda", "alt_cuda"], default="reg")
    parser.add_argument('--shared_backbone', action='store_true')
    parser.add_argument('--corr_levels', type=int, default={corr_levels})
    parser.add_argument('--corr_radius', type=int, default=4)
    parser.add_argument('--n_downsample', type=int, default=2)
    parser.add_argument('--slow_fast_gru', action='store_true')
    parser.add_argument('--n_gru_layers', type=int, default=3)
    parser.add_argument('--hidden_dims', nargs='+', type=int, default=[128]*3)
{extra_args}    args = parser.parse_args()

    torch.manual_seed(1234)
    np.random.seed(1234)

    Path("checkpoints").mkdir(exist_ok=True, parents=True)

    train(args)
'''

# Upstream's loss by its signature and its (loss, metrics) return, with a body written here: the
# diffs replace its call in the loop, so only the name, the arguments and the return matter.
LOSS = '''def sequence_loss({preds}, {init}{gt}, valid, loss_gamma=0.9, {limit}):
    """The L1 sequence loss of the upstream file, on positive disparity."""
    keep = ((valid >= 0.5) & ({gt}.abs().sum(dim=1) < {limit_name})).unsqueeze(1)
    n = len({preds})
    decay = loss_gamma ** (15 / (n - 1))
    total = {init_term}
    for i, pred in enumerate({preds}):
        total = total + decay ** (n - i - 1) * (pred - {gt}).abs()[keep].mean()
    err = (({preds}[-1] - {gt}) ** 2).sum(dim=1).sqrt()[keep[:, 0]]
    return total, {{f"{{k}}px": (err < k).float().mean().item() for k in (1, 3, 5)}} | {{"epe": err.mean().item()}}'''
RAFT_LOSS = LOSS.format(preds="flow_preds", init="", gt="flow_gt", limit="max_flow=700", limit_name="max_flow",
                        init_term="0.0")
IGEV_LOSS = LOSS.format(preds="disp_preds", init="disp_init_pred, ", gt="disp_gt", limit="max_disp=192",
                        limit_name="max_disp", init_term="F.smooth_l1_loss(disp_init_pred[keep], disp_gt[keep])")

FAMILIES = {
    "raft": dict(module="raft_stereo", cls="RAFTStereo", loss_def=RAFT_LOSS, unpack="image1, image2, flow, valid",
                 call="flow_predictions = model(image1, image2, iters=args.train_iters)",
                 loss_call="loss, metrics = sequence_loss(flow_predictions, flow, valid)", name="raft-stereo",
                 corr_levels=4, extra_args="", gt="-disp", core=RAFT_CORE),
    "igev": dict(module="igev_stereo", cls="IGEVStereo", loss_def=IGEV_LOSS, unpack="image1, image2, disp_gt, valid",
                 call="disp_init_pred, disp_preds = model(image1, image2, iters=args.train_iters)",
                 loss_call="loss, metrics = sequence_loss(disp_preds, disp_init_pred, disp_gt, valid, "
                           "max_disp=args.max_disp)",
                 name="igev-stereo", corr_levels=2, gt="disp", core=IGEV_CORE,
                 extra_args="    parser.add_argument('--max_disp', type=int, default=192)\n"),
}


def apply_diff(script: str, diff: str) -> str:
    """Apply a docs diff: context lines ' ' (found in order), removals '-', additions '+'
    (placed after the last matched line), '...' skips."""
    lines: List[str] = script.split("\n")
    at = 0
    for raw in diff.rstrip("\n").split("\n"):
        mark, text = raw[:1], raw[1:]
        if not raw or text.strip() == "...":
            continue
        if mark in (" ", "-"):
            matches = [i for i in range(at, len(lines)) if lines[i].rstrip() == text.rstrip()]
            assert matches, f"the docs diff's line {text.strip()!r} is not in upstream's file"
            i = matches[0]
            if mark == "-":
                del lines[i]
                at = i
            else:
                at = i + 1
        else:
            assert mark == "+", raw
            lines.insert(at, text)
            at += 1
    return "\n".join(lines)


def _counts(diff: str):
    lines = diff.rstrip("\n").split("\n")
    return sum(x.startswith("+") for x in lines), sum(x.startswith("-") for x in lines)


def _diff(which: str) -> str:
    return next(d for d in DIFFS if ("IGEVStereo" in d) == (which == "igev"))


def test_the_docs_say_each_diffs_true_line_count():
    raft_added, raft_removed = _counts(_diff("raft"))
    assert (raft_added, raft_removed) == (2, 0)
    assert "2 added lines" in PAGE
    igev_added, igev_removed = _counts(_diff("igev"))
    assert f"{igev_added + igev_removed} changed lines ({igev_added} added, {igev_removed} replaced)" in PAGE
    assert all(len(x) <= 110 for d in DIFFS for x in d.split("\n"))


def _stubs(monkeypatch):
    """What upstream imports that a CPU test machine may lack (tqdm, TensorBoard), and CUDA."""
    if importlib.util.find_spec("tqdm") is None:
        tqdm = types.ModuleType("tqdm")
        tqdm.__spec__ = importlib.machinery.ModuleSpec("tqdm", None)
        tqdm.tqdm = lambda it, **kw: it
        monkeypatch.setitem(sys.modules, "tqdm", tqdm)

    class SummaryWriter:
        def __init__(self, *a, **k):
            self.scalars = []

        def add_scalar(self, *a):
            self.scalars.append(a)

        def close(self):
            pass

    board = types.ModuleType("torch.utils.tensorboard")  # always: no event files from a test
    board.SummaryWriter = SummaryWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", board)
    monkeypatch.setattr(torch.nn.Module, "cuda", lambda self, *a, **k: self)
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *a, **k: self)


def _checkout(root: Path, which: str, diff: str = None) -> Path:
    f = FAMILIES[which]
    (root / "core").mkdir(parents=True)
    (root / "core" / "__init__.py").write_text("")
    (root / "core" / f"{f['module']}.py").write_text(f["core"])
    (root / "core" / "stereo_datasets.py").write_text(DATASETS.format(gt=f["gt"]))
    (root / "evaluate_stereo.py").write_text(EVALUATE.format(module=f["module"], cls=f["cls"]))
    script = TRAIN.format(**{k: v for k, v in f.items() if k not in ("gt", "core")})
    (root / "train_stereo.py").write_text(apply_diff(script, diff) if diff is not None else script)
    return root / "train_stereo.py"


def _run(script: Path, argv: List[str], monkeypatch) -> None:
    monkeypatch.chdir(script.parent)
    monkeypatch.syspath_prepend(str(script.parent))
    for name in [n for n in sys.modules if n == "core" or n.startswith("core.") or n == "evaluate_stereo"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "argv", [str(script), *argv])
    runpy.run_path(str(script), run_name="__main__")


ARGV = {"raft": ["--train_iters", "2", "--num_steps", "1"],
        "igev": ["--train_iters", "2", "--num_steps", "1", "--hidden_dims", "32", "32", "32", "--max_disp", "64"]}


@pytest.mark.parametrize("which", ["raft", "igev"])
def test_the_converted_upstream_script_trains_two_steps_with_the_sru(which, tmp_path, monkeypatch):
    _stubs(monkeypatch)
    script = _checkout(tmp_path / which, which, _diff(which))
    _run(script, ARGV[which], monkeypatch)
    saved = torch.load(tmp_path / which / "checkpoints" / f"{FAMILIES[which]['name']}.pth", weights_only=True)
    sru = [k for k in saved if k.startswith("module.sru.")]
    assert sru, "the converted script trained without the SRU"
    assert all(torch.isfinite(saved[k]).all() for k in saved)


def test_upstream_igev_script_unconverted_builds_upstreams_model(tmp_path, monkeypatch):
    """The stand-in is faithful: without the conversion the script reaches upstream's IGEVStereo."""
    _stubs(monkeypatch)
    script = _checkout(tmp_path / "plain", "igev")
    with pytest.raises(RuntimeError, match="timm"):
        _run(script, ARGV["igev"], monkeypatch)


def test_an_igev_import_where_upstreams_was_is_undone_by_the_star_import(tmp_path, monkeypatch):
    """Why the docs place the import after ``from evaluate_stereo import *``."""
    _stubs(monkeypatch)
    diff = _diff("igev").replace(" from evaluate_stereo import *\n", " from core.igev_stereo import IGEVStereo\n", 1)
    script = _checkout(tmp_path / "early", "igev", diff)
    with pytest.raises(RuntimeError, match="timm"):
        _run(script, ARGV["igev"], monkeypatch)
