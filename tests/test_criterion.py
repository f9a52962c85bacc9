"""stepwise_criterion: upstream's training loops with two added lines and nothing else
changed compute exactly what wrap + stepwise_loss compute, record every update (also
under nn.DataParallel), and come off the model bit for bit."""
from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from stepreg import StepwiseConfig, stepwise_loss, training_metrics
from stepreg.adapters import stepwise_criterion, wrap
from stepreg.adapters.igev_stereo import IGEVStereo, IGEVStereoConfig
from stepreg.adapters.raft_stereo import RAFTStereo, RAFTStereoConfig


torch.set_num_threads(1)

# The documented conversion of upstream's train_stereo.py (docs/plugin.md) is applied and trained
# in tests/test_conversions.py; these tests hold the criterion itself to wrap + stepwise_loss.


def _batch(positive: bool):
    g = torch.Generator().manual_seed(0)
    left = torch.rand(2, 3, 64, 128, generator=g) * 255
    right = torch.roll(left, -3, -1)
    gt = torch.full((2, 1, 64, 128), 3.0) + torch.rand(2, 1, 64, 128, generator=g)
    valid = (torch.rand(2, 64, 128, generator=g) > 0.2).float()
    return left, right, gt if positive else -gt, valid


@pytest.mark.parametrize("family", ["raft", "igev"])
def test_criterion_equals_wrap_and_stepwise_loss(family):
    torch.manual_seed(0)
    model = RAFTStereo(RAFTStereoConfig.tiny()) if family == "raft" else IGEVStereo(IGEVStereoConfig.tiny())
    model.train()
    twin = copy.deepcopy(model)
    left, right, gt, valid = _batch(positive=family == "igev")
    criterion = stepwise_criterion(model)
    out = model(left, right, iters=3)
    loss, metrics = criterion(*((out, gt, valid) if family == "raft" else (out[1], out[0], gt, valid)))
    ref = wrap(twin)(left, right, iters=3)
    gt_pos = gt.abs()
    config = criterion.config
    expected = stepwise_loss(ref, gt_pos, valid, config=config)
    torch.testing.assert_close(loss, expected, rtol=1e-6, atol=1e-6)
    for k, v in training_metrics(ref, gt_pos, valid, max_disp=config.max_disp).items():
        torch.testing.assert_close(metrics[k], v)
    loss.backward()
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in model.update_block.parameters())
    assert config == StepwiseConfig.paper(m=5.0 if family == "raft" else 2.0,
                                          max_disp=700.0 if family == "raft" else 192.0)


def test_criterion_needs_a_forward_pass_and_comes_off_bit_for_bit():
    torch.manual_seed(0)
    model = RAFTStereo(RAFTStereoConfig.tiny()).train()
    left, right, gt, valid = _batch(positive=False)
    torch.manual_seed(1)
    before = [p.clone() for p in model(left, right, iters=2)]
    criterion = stepwise_criterion(model, sru=True)
    with pytest.raises(ValueError, match="no forward pass"):
        criterion([torch.zeros(2, 1, 64, 128)], gt, valid)
    preds = model(left, right, iters=2)
    criterion(preds, gt, valid)
    with pytest.raises(ValueError, match="no forward pass"):  # each pass is used once
        criterion(preds, gt, valid)
    criterion.remove()
    assert not hasattr(model, "sru")
    torch.manual_seed(1)
    after = model(left, right, iters=2)
    assert all(torch.equal(a, b) for a, b in zip(before, after))


def test_criterion_under_dataparallel_on_cpu():
    torch.manual_seed(0)
    model = nn.DataParallel(RAFTStereo(RAFTStereoConfig.tiny()).train())
    left, right, gt, valid = _batch(positive=False)
    criterion = stepwise_criterion(model)
    loss, _ = criterion(model(left, right, iters=2), gt, valid)
    assert torch.isfinite(loss) and len(criterion.last.deltas) == 2
