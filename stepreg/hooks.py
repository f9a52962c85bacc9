"""Forward hooks on an iterative model's update block.

Both RAFT-Stereo and IGEV-Stereo (upstream and ours) call their update block
once per update as ``update_block(net, inp, features, disp, ...)`` and get back
``(net, mask, delta)``: ``features`` are the cost-volume features the block
reads (RAFT-Stereo: the correlation lookup; IGEV-Stereo: the combined geometry
features), ``disp`` the current low-resolution estimate (RAFT-Stereo: flow =
−disparity, 2 channels; IGEV-Stereo: disparity) and ``delta`` the update added to
it. RAFT-Stereo's slow-fast mode also calls it with ``update=False`` to refresh
hidden states only; such calls return the hidden states and are passed through.

* :func:`attach_update_hook` makes the block's delta range-controlled by a
  Stepwise Regression Unit without touching the model's code.
* :class:`UpdateRecorder` records, for every update, the disparity before it and
  the update itself, which the low-resolution term of
  :func:`stepreg.stepwise_loss` needs.

The SRU hook is registered in front of every other forward hook of the block,
so a recorder always sees the range-controlled delta, whichever was attached
first.
"""
from __future__ import annotations

from typing import List, Optional, Union

import torch
from torch import nn

__all__ = ["attach_update_hook", "UpdateHookHandle", "UpdateRecorder"]

ArgRef = Union[int, str]


def _arg(args: tuple, kwargs: dict, ref: ArgRef, names: tuple) -> Optional[torch.Tensor]:
    if isinstance(ref, int) and len(args) > ref:
        return args[ref]
    for name in ((ref,) if isinstance(ref, str) else ()) + names:
        if name in kwargs:
            return kwargs[name]
    return None


def _is_update_call(kwargs: dict, output) -> bool:
    return kwargs.get("update", True) is not False and isinstance(output, tuple) and len(output) == 3


FEATURE_NAMES = ("corr", "geo_feat", "features")
DISP_NAMES = ("flow", "disp")


class UpdateHookHandle:
    """Returned by :func:`attach_update_hook`; ``remove()`` detaches the hook and
    unregisters the module it added (``model.<name>``)."""

    def __init__(self, model: nn.Module, name: str, handles: list) -> None:
        self._model, self._name, self._handles = model, name, handles

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []
        if self._name in self._model._modules:
            del self._model._modules[self._name]


def attach_update_hook(
    model: nn.Module,
    unit: nn.Module,
    *,
    name: str = "sru",
    after: int = 0,
    features_arg: ArgRef = 2,
    update_block: str = "update_block",
) -> UpdateHookHandle:
    """Register ``unit`` as ``model.<name>`` and replace every update's delta by
    ``unit(delta, features)``.

    Args:
        model: a model with an ``update_block`` submodule called as described
            in this module's docstring.
        unit: e.g. :class:`stepreg.StepwiseRegressionUnit`; called as
            ``unit(delta, features)`` and must return a tensor of delta's shape.
        name: attribute under which the unit is registered on the model (a
            registered submodule: its parameters train, DDP and ``state_dict``
            see it as ``<name>.*``).
        after: how many first updates of each forward pass stay unconstrained
            (the paper's num_GRU + num_SRU ablation).
        features_arg: position (or keyword) of the features in the update call.

    Returns an :class:`UpdateHookHandle`; after ``remove()`` the model computes
    exactly what it computed before.
    """
    block = getattr(model, update_block, None)
    if not isinstance(block, nn.Module):
        raise ValueError(f"model has no submodule {update_block!r} to hook (got {type(block).__name__})")
    if name in model._modules:
        raise ValueError(f"model already has a submodule named {name!r}; remove it first")
    if not isinstance(after, int) or after < 0:
        raise ValueError(f"after must be a non-negative int, got {after!r}")
    model.add_module(name, unit)
    calls = [0]

    def reset(_module, _args):
        calls[0] = 0

    def hook(_module, args, kwargs, output):
        if not _is_update_call(kwargs, output):
            return None
        index = calls[0]
        calls[0] += 1
        if index < after:
            return None
        features = _arg(args, kwargs, features_arg, FEATURE_NAMES)
        if features is None:
            raise ValueError("the update block was called without cost-volume features to feed the SRU")
        net, mask, delta = output
        return net, mask, unit(delta, features)

    handles = [
        model.register_forward_pre_hook(reset),
        block.register_forward_hook(hook, with_kwargs=True, prepend=True),
    ]
    return UpdateHookHandle(model, name, handles)


class UpdateRecorder:
    """Record every update of an update block, inside a ``with`` block.

    ``prevs[k]``: the low-resolution disparity before update k, detached,
    [B,1,h,w]; ``deltas[k]``: update k with its autograd graph (the
    low-resolution loss trains through it), taken after an attached SRU; both in
    positive-disparity convention (``negate=True`` for models that work in flow
    = −disparity, i.e. RAFT-Stereo; only the first channel is kept).

    Example::

        with UpdateRecorder(model.update_block, negate=True) as rec:
            flow_preds = model(left, right, iters=12)
        loss = stepwise_loss([-f for f in flow_preds], gt, prevs=rec.prevs, deltas=rec.deltas)
    """

    def __init__(self, update_block: nn.Module, *, negate: bool = False, disp_arg: ArgRef = 3) -> None:
        if not isinstance(update_block, nn.Module):
            raise TypeError(f"update_block must be an nn.Module, got {type(update_block).__name__}")
        self.block, self.sign, self.disp_arg = update_block, (-1.0 if negate else 1.0), disp_arg
        self.prevs: List[torch.Tensor] = []
        self.deltas: List[torch.Tensor] = []
        self._handle = None

    def _hook(self, _module, args, kwargs, output):
        if not _is_update_call(kwargs, output):
            return None
        disp = _arg(args, kwargs, self.disp_arg, DISP_NAMES)
        if disp is None:
            raise ValueError("the update block was called without the current disparity")
        delta = output[2]
        self.prevs.append(self.sign * disp[:, :1].detach())
        self.deltas.append(self.sign * delta[:, :1])
        return None

    def clear(self) -> None:
        self.prevs, self.deltas = [], []

    def __enter__(self) -> "UpdateRecorder":
        self.clear()
        self._handle = self.block.register_forward_hook(self._hook, with_kwargs=True)
        return self

    def __exit__(self, *exc) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None
