"""The losses in torch's conventions: a functional and an nn.Module per loss, the same
arguments in the same order (predictions, target, valid mask, then keyword-only options),
a Tensor back, the parts of the stepwise objective in one documented way, the same mask
shapes everywhere, and the fused sweeps the default only where they were measured."""
from __future__ import annotations

import inspect

import pytest
import torch

import stepreg
from stepreg import StepwiseConfig
from stepreg.dape import (EdgeAwareLoss, EdgeEstimatorBCELoss, EdgeEstimatorLoss, edge_aware_loss,
                          edge_estimator_bce_loss, edge_estimator_loss)

torch.set_num_threads(1)
CFG = StepwiseConfig.paper("raft_stereo", low_res=False)


def _case(seed=0, n=3):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(2, 1, 8, 16, generator=g) * 30
    preds = [(gt + torch.randn(2, 1, 8, 16, generator=g) * 4).requires_grad_() for _ in range(n)]
    valid = torch.rand(2, 8, 16, generator=g) > 0.3  # [B,H,W], as upstream's loaders give it
    return preds, gt, valid


PAIRS = [  # (functional, module factory, call arguments)
    (stepreg.stepwise_loss, lambda: stepreg.StepwiseLoss(CFG), lambda c: (c[0], c[1], c[2]), {"config": CFG}),
    (stepreg.sequence_loss, lambda: stepreg.SequenceLoss(), lambda c: (c[0], c[1], c[2]), {}),
    (stepreg.cb_l1_loss, lambda: stepreg.CBL1Loss(), lambda c: (c[0][0], c[1], c[2]), {}),
    (stepreg.cb_smooth_l1_loss, lambda: stepreg.CBSmoothL1Loss(), lambda c: (c[0][0], c[1], c[2]), {}),
    (edge_estimator_loss, lambda: EdgeEstimatorLoss(), lambda c: (torch.sigmoid(c[0][0]), c[1], c[2]), {}),
    (edge_estimator_bce_loss, lambda: EdgeEstimatorBCELoss(), lambda c: (torch.sigmoid(c[0][0]), c[1], c[2]), {}),
    (edge_aware_loss, lambda: EdgeAwareLoss(), lambda c: (c[0], torch.rand(2, 1, 8, 16)), {}),
]


@pytest.mark.parametrize("functional, module, args, kwargs", PAIRS, ids=[p[0].__name__ for p in PAIRS])
def test_each_loss_is_a_functional_and_a_module_returning_the_same_tensor(functional, module, args, kwargs):
    case = _case()
    torch.manual_seed(0)
    a = args(case)
    out = module()(*a)
    assert isinstance(out, torch.Tensor) and out.dim() == 0 and out.dtype == torch.float32
    torch.testing.assert_close(out, functional(*a, **kwargs), rtol=0, atol=0)
    out.backward()  # criterion(...).backward() works
    assert case[0][0].grad is not None


@pytest.mark.parametrize("functional, module", [(p[0], p[1]) for p in PAIRS], ids=[p[0].__name__ for p in PAIRS])
def test_arguments_come_in_one_order(functional, module):
    fparams = list(inspect.signature(functional).parameters.values())
    mparams = list(inspect.signature(type(module()).forward).parameters.values())[1:]
    positional = [p.name for p in fparams if p.kind is p.POSITIONAL_OR_KEYWORD]
    assert positional == [p.name for p in mparams if p.kind is p.POSITIONAL_OR_KEYWORD]
    assert len(positional) in (2, 3) and (len(positional) == 2 or positional[2] == "valid")
    if functional.__module__.startswith("stepreg.losses"):
        assert positional[:2] == ["input", "target"]
    assert all(p.kind is p.KEYWORD_ONLY for p in fparams[len(positional):])


def test_stepwise_parts_in_one_call():
    preds, gt, valid = _case()
    cfg = StepwiseConfig.paper("igev_stereo", low_res=False)
    init = gt + 3
    total = stepreg.stepwise_loss(preds, gt, valid, init=init, config=cfg)
    terms = stepreg.stepwise_loss(preds, gt, valid, init=init, config=cfg, return_terms=True)
    assert isinstance(terms, stepreg.StepwiseLossResult)
    assert torch.equal(terms.total, total) and float(terms.init) > 0
    torch.testing.assert_close(terms.total, terms.init + terms.clip + terms.full)
    module_terms = stepreg.StepwiseLoss(cfg, return_terms=True)(preds, gt, valid, init=init)
    assert torch.equal(module_terms.total, total)
    with pytest.raises(TypeError, match="return_terms"):
        stepreg.stepwise_loss(preds, gt, config=cfg, return_terms=1)


@pytest.mark.parametrize("loss", [stepreg.cb_l1_loss, stepreg.cb_smooth_l1_loss])
def test_every_loss_takes_the_same_mask_shapes(loss):
    preds, gt, valid = _case()
    x = preds[0]
    reference = loss(x, gt, valid[:, None])
    for mask in (valid, valid.float(), valid[:, None].float()):
        torch.testing.assert_close(loss(x, gt, mask), reference, rtol=0, atol=0)
    with pytest.raises(ValueError, match="valid must have shape"):
        loss(x, gt, valid[:, :4])
    with pytest.raises(TypeError):
        loss(x, gt, [True])




@pytest.mark.parametrize("functional, module, args, kwargs", PAIRS, ids=[p[0].__name__ for p in PAIRS])
def test_a_target_without_its_channel_is_taken_or_named_with_the_fix(functional, module, args, kwargs):
    """Ground truth as loaders give it, [B,H,W]: the sequence losses take it as they take such a
    mask (the same numbers), as the edge loss takes its pseudo label; every other loss refuses it
    naming ``unsqueeze(1)``, and a prediction without its channel is refused naming it."""
    case = _case()
    full = args(case)
    reference = functional(*full, **kwargs)
    squeezed = list(full)
    squeezed[1] = full[1][:, 0]
    if functional in (stepreg.stepwise_loss, stepreg.sequence_loss, edge_aware_loss):
        torch.testing.assert_close(functional(*squeezed, **kwargs), reference, rtol=0, atol=0)
        torch.testing.assert_close(module()(*squeezed), reference, rtol=0, atol=0)
    else:
        with pytest.raises(ValueError, match=r"unsqueeze\(1\)"):
            functional(*squeezed, **kwargs)
    with pytest.raises(ValueError, match=r"unsqueeze\(1\)"):
        bad = list(full)
        bad[0] = [p[:, 0] for p in full[0]] if isinstance(full[0], list) else full[0][:, 0]
        functional(*bad, **kwargs)


def test_check_inputs_takes_the_target_as_the_losses_do():
    preds, gt, valid = _case()
    stepreg.check_inputs(preds, gt[:, 0], valid)
    with pytest.raises(ValueError, match="opposite sign"):
        stepreg.check_inputs([-p for p in preds], gt[:, 0], valid)


def test_every_loss_documents_its_maths_and_shapes():
    """kornia's convention: every loss, functional and module, has a ``.. math::`` block and a
    ``Shape:`` section in its docstring."""
    import stepreg.dape as dape

    losses = [stepreg.cb_l1_loss, stepreg.cb_smooth_l1_loss, stepreg.CBL1Loss, stepreg.CBSmoothL1Loss,
              stepreg.sequence_loss, stepreg.SequenceLoss, stepreg.stepwise_loss, stepreg.StepwiseLoss,
              dape.edge_estimator_loss, dape.edge_estimator_bce_loss, dape.edge_aware_loss, dape.EdgeEstimatorLoss,
              dape.EdgeEstimatorBCELoss, dape.EdgeAwareLoss]
    for loss in losses:
        assert ".. math::" in loss.__doc__ and "Shape:" in loss.__doc__, loss.__name__
    assert "FUSED_DEVICES" not in stepreg.stepwise_loss.__doc__ and "float64" in stepreg.stepwise_loss.__doc__
