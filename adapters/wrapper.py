"""One forward pass, every quantity stepwise_loss needs, for either model."""
from __future__ import annotations

from typing import List, NamedTuple, Optional, Union

import torch
from torch import nn

from stepreg.hooks import UpdateRecorder

from .spec import ModelSpec, spec_for

__all__ = ["StepwiseOutput", "StepwiseWrapper", "wrap", "model_kind"]


class StepwiseOutput(NamedTuple):
    """Outputs of a training forward pass, in positive disparity (pixels).

    init: full-resolution initial disparity [B,1,H,W] (IGEV-Stereo) or None
    (RAFT-Stereo starts from zero); preds: N full-resolution predictions
    [B,1,H,W]; prevs: N low-resolution disparities before each update
    [B,1,H/f,W/f] (detached); deltas: the N updates with their graph (after the
    SRU when one is attached); factor: f, the ratio of the two resolutions.
    """

    init: Optional[torch.Tensor]
    preds: List[torch.Tensor]
    prevs: List[torch.Tensor]
    deltas: List[torch.Tensor]
    factor: int


def model_kind(model: nn.Module) -> str:
    """The registered family name of ``model`` (``"raft_stereo"``, ``"igev_stereo"``, ...):
    :func:`stepreg.adapters.spec_for` ``(model).name``."""
    return spec_for(model).name


class StepwiseWrapper(nn.Module):
    """``forward(left, right, iters=12)`` → :class:`StepwiseOutput`.

    Wraps a RAFT-Stereo or IGEV-Stereo model (ours or an upstream object) in
    its training call; images [B,3,H,W] in 0–255 as the models expect. The
    wrapped model is a registered submodule (``.model``), so optimisers, DDP
    and ``state_dict`` (keys prefixed ``model.``) see every parameter, an
    attached SRU's included.
    """

    def __init__(self, model: nn.Module, kind: Union[str, ModelSpec, None] = None) -> None:
        super().__init__()
        spec = spec_for(model, kind)
        if not isinstance(getattr(model, "update_block", None), nn.Module):
            raise ValueError(f"{type(model).__name__} has no update_block submodule")
        self.model, self.spec = model, spec
        self.kind = spec.name
        self.factor = spec.factor(model)

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 12, **kwargs) -> StepwiseOutput:
        with UpdateRecorder(self.model.update_block, negate=self.spec.sign < 0) as rec:
            out = self.model(left, right, iters=iters, **kwargs)
        init, preds = self.spec.training_outputs(out)
        return StepwiseOutput(init, preds, rec.prevs, rec.deltas, self.factor)


def wrap(model: nn.Module, kind: Union[str, ModelSpec, None] = None) -> StepwiseWrapper:
    """Wrap a model so that one call gives everything :func:`stepreg.stepwise_loss` takes::

        out = wrap(model)(left, right, iters=12)
        loss = stepwise_loss(out.preds, gt, valid, init=out.init, prevs=out.prevs,
                             deltas=out.deltas, config=config)
    """
    return StepwiseWrapper(model, kind)
