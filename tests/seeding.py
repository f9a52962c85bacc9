"""Deterministic, key-seeded weights for the fixtures in tests/data.

Every reference file under ``tests/data`` that depends on model weights was
produced with the state dict returned by :func:`seeded_state_dict`, so a test
can rebuild the exact weights from the key names alone (no checkpoint files).

Rule, per state-dict key ``k`` with shape ``s`` (one ``torch.Generator``
seeded with ``zlib.crc32(k.encode())`` per key):

* ``...num_batches_tracked``: zeros, int64;
* ``...running_mean``: ``(rand(s) - 0.5) * 0.2``;
* ``...running_var``: ``rand(s) * 0.5 + 0.75``;
* tensors with >= 2 dims: ``randn(s) / sqrt(prod(s[1:]))``;
* other keys ending in ``weight``: ``1 + 0.1 * randn(s)``;
* everything else: ``0.1 * randn(s)``.

Import it from a test as ``from seeding import seeded_state_dict`` (pytest's
default "prepend" import mode puts ``tests/`` on ``sys.path``; ``tests/`` has
no ``__init__.py``).
"""
from __future__ import annotations

import math
import zlib
from typing import Mapping, Sequence, Union

import torch
from torch import nn

__all__ = ["seeded_state_dict", "seeded_tensor"]

Shape = Union[Sequence[int], torch.Size]


def seeded_tensor(key: str, shape: Shape) -> torch.Tensor:
    """The tensor the seeding rule gives state-dict key ``key`` of shape ``shape``."""
    shape = tuple(int(n) for n in shape)
    g = torch.Generator()
    g.manual_seed(zlib.crc32(key.encode()))
    if key.endswith("num_batches_tracked"):
        return torch.zeros(shape, dtype=torch.int64)
    if key.endswith("running_mean"):
        return (torch.rand(shape, generator=g) - 0.5) * 0.2
    if key.endswith("running_var"):
        return torch.rand(shape, generator=g) * 0.5 + 0.75
    if len(shape) >= 2:
        return torch.randn(shape, generator=g) / math.sqrt(math.prod(shape[1:]))
    if key.endswith("weight"):
        return 1.0 + 0.1 * torch.randn(shape, generator=g)
    return 0.1 * torch.randn(shape, generator=g)


def seeded_state_dict(model_or_shapes: Union[nn.Module, Mapping[str, Shape]]) -> dict:
    """Seeded state dict for a module (its own keys) or a ``{key: shape}`` mapping.

    Key order is that of ``model.state_dict()`` / the mapping.  Aliased keys
    (``norm3.*`` and ``downsample.1.*`` of a ResidualBlock name one tensor)
    get different values; ``load_state_dict`` visits ``downsample.1`` last, so
    its values are the ones a loaded module ends up with.
    """
    if isinstance(model_or_shapes, nn.Module):
        shapes = {k: v.shape for k, v in model_or_shapes.state_dict().items()}
    else:
        shapes = dict(model_or_shapes)
    return {k: seeded_tensor(k, s) for k, s in shapes.items()}
