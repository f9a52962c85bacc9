"""Pixel-count normalisers that make a distributed step equal a single-process one: with
``count_reduce=mean_count`` a loss divides its rank's sum by the mean count over ranks, so
DDP's averaged gradient is that of (sum over all ranks) / (count over all ranks)."""
from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.distributed as dist

__all__ = ["mean_count", "inverse_count", "CountReduce"]

#: A function that reduces a pixel count across processes (``None``: this process only).
CountReduce = Optional[Callable[[torch.Tensor], torch.Tensor]]


def mean_count(count: torch.Tensor) -> torch.Tensor:
    """All-reduce a pixel count (SUM) and divide by the world size; the identity
    when torch.distributed is not initialised. Asynchronous on NCCL (no host sync)."""
    if not (dist.is_available() and dist.is_initialized()):
        return count
    total = count.detach().float().clone()
    dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return total / dist.get_world_size()


def inverse_count(count: torch.Tensor, count_reduce: CountReduce = None) -> torch.Tensor:
    """``1 / count`` (after ``count_reduce``), and 1 where the count is 0, so an
    empty selection gives a zero loss rather than NaN."""
    c = count.float()
    if count_reduce is not None:
        c = count_reduce(c)
    return 1.0 / torch.where(c > 0, c, torch.ones_like(c))
