"""How an iterative model's update blocks are found (:func:`find_update_blocks`) and their calls
read (:class:`UpdateReader`), the model inside its wrappers (:func:`unwrap`)."""
from __future__ import annotations

from typing import Any, List, NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import nn

__all__ = ["UpdateReader", "UpdateCall", "DEFAULT_READER", "find_update_blocks", "UpdateBlocks", "unwrap",
           "encoder_width"]

ArgRef = Union[int, str]
#: Which modules are the update blocks: names or modules (``None``: found by the probe).
UpdateBlocks = Optional[Sequence[Union[str, nn.Module]]]


class UpdateCall(NamedTuple):
    """One update as read from an update block's call: the low-resolution estimate
    before it (model convention), the update, and the cost-volume features read."""

    disp: torch.Tensor
    delta: torch.Tensor
    features: Optional[torch.Tensor]


def _arg(args: tuple, kwargs: dict, ref: ArgRef, names: tuple) -> Optional[torch.Tensor]:
    if isinstance(ref, int) and len(args) > ref:
        return args[ref]
    return next((kwargs[name] for name in ((ref,) if isinstance(ref, str) else ()) + names if name in kwargs), None)


class UpdateReader:
    """How to read an update block's call (subclass it for another layout); the default is
    ``block(net, inp, features, disp, ..., update=True) -> (net, mask, delta)``; calls with
    ``update=False`` or another kind of output are not updates.

    Args:
        features_arg, disp_arg: position (or keyword) of the features and of the
            current estimate; the usual keyword names are tried too.
        delta_index: position of the update in the returned tuple.
        output_len: length of the returned tuple of an update call.
    """

    FEATURE_NAMES = ("corr", "geo_feat", "features")
    DISP_NAMES = ("flow", "disp")

    def __init__(self, features_arg: ArgRef = 2, disp_arg: ArgRef = 3, delta_index: int = 2,
                 output_len: int = 3) -> None:
        self.features_arg, self.disp_arg = features_arg, disp_arg
        self.delta_index, self.output_len = delta_index, output_len

    def read(self, args: tuple, kwargs: dict, output: Any) -> Optional[UpdateCall]:
        """The update this call made, or None when the call is not an update."""
        if kwargs.get("update", True) is False or not (isinstance(output, tuple) and len(output) == self.output_len):
            return None
        delta = output[self.delta_index]
        disp = _arg(args, kwargs, self.disp_arg, self.DISP_NAMES)
        if not isinstance(delta, torch.Tensor) or not isinstance(disp, torch.Tensor):
            return None
        return UpdateCall(disp, delta, _arg(args, kwargs, self.features_arg, self.FEATURE_NAMES))

    def with_delta(self, output: tuple, delta: torch.Tensor) -> tuple:
        """``output`` with its update replaced by ``delta``."""
        out = list(output)
        out[self.delta_index] = delta
        return tuple(out)


#: The reader of the usual call, ``update_block(net, inp, features, disp, ...) -> (net, mask, delta)``.
DEFAULT_READER = UpdateReader()


def find_update_blocks(model: nn.Module, update_blocks: UpdateBlocks = None) -> List[Tuple[str, nn.Module]]:
    """``(name, module)`` of the modules that produce ``model``'s disparity updates.

    With ``update_blocks`` (names as in ``model.named_modules()``, or modules),
    exactly those; otherwise every submodule whose own attribute name contains
    ``"update"`` (``update_block``, ``update_block2``, ``scale_update``, ...),
    outermost first, not those inside one already taken.

    Raises ``ValueError`` naming what to pass when there is none, or when a given
    name or module is not a submodule of ``model``.

    Example:
        >>> from torch import nn
        >>> model = nn.Module()
        >>> model.encoder, model.update_block = nn.Conv2d(3, 8, 3), nn.Identity()
        >>> [name for name, _ in find_update_blocks(model)]
        ['update_block']
        >>> [name for name, _ in find_update_blocks(model, ["encoder"])]
        ['encoder']
    """
    named = dict(model.named_modules())
    if update_blocks is not None:
        if isinstance(update_blocks, (str, nn.Module)):
            update_blocks = [update_blocks]
        by_id = {id(m): n for n, m in named.items()}
        found = []
        for block in update_blocks:
            name = block if isinstance(block, str) else by_id.get(id(block))
            if not name or name not in named:
                raise ValueError(f"update_blocks: {block!r} is not a submodule of {type(model).__name__}")
            found.append((name, named[name]))
        if not found:
            raise ValueError("update_blocks is empty")
        return found
    found = []
    for name, module in named.items():
        last = name.rpartition(".")[2]
        if name and "update" in last.lower() and not any(name.startswith(f + ".") for f, _ in found):
            found.append((name, module))
    if not found:
        raise ValueError(
            f"{type(model).__name__} has no submodule named like an update block (update_block, ...): pass "
            f"update_blocks=[...] (the modules that return the disparity updates) and, if their call differs "
            f"from (net, inp, features, disp) -> (net, mask, delta), reader=UpdateReader(...)"
        )
    return found


def unwrap(model: nn.Module) -> nn.Module:
    """The model inside ``nn.DataParallel`` / ``DistributedDataParallel`` /
    ``torch.compile`` wrappers (nested ones too); ``model`` itself otherwise.

    Example:
        >>> from torch import nn
        >>> net = nn.Linear(2, 2)
        >>> unwrap(nn.DataParallel(net)) is net, unwrap(net) is net
        (True, True)
    """
    seen = set()
    while id(model) not in seen:
        seen.add(id(model))
        if isinstance(model, (nn.DataParallel, nn.parallel.DistributedDataParallel)):
            model = model.module
        elif hasattr(model, "_orig_mod") and isinstance(model._orig_mod, nn.Module):  # torch.compile
            model = model._orig_mod
    return model


def encoder_width(block: nn.Module) -> Optional[int]:
    """The input channels of an update block's ``encoder.convc1`` (RAFT-Stereo's / IGEV-Stereo's
    layout), or None."""
    conv = getattr(getattr(block, "encoder", None), "convc1", None)
    return int(conv.in_channels) if isinstance(conv, nn.Conv2d) else None


def _first_tensor(args: tuple, kwargs: dict) -> Optional[torch.Tensor]:
    """The first 4-D tensor a model was called with (a dict's values too: OpenStereo's call)."""
    return next((v for x in (*args, *kwargs.values()) for v in (x.values() if isinstance(x, dict) else (x,))
                 if isinstance(v, torch.Tensor) and v.dim() == 4), None)
