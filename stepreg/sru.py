"""SR-Stereo's stepwise regression unit (SRU).

An iterative stereo model (RAFT-Stereo, IGEV-Stereo, ...) predicts an
unbounded disparity update ``delta_ori`` at every iteration.  The SRU replaces
it by a *range-controlled* clip::

    delta = m * tanh(delta_ori / m) * (1 + 0.5 * w),    w = sigmoid(conv3(layer1(f_G)))

where ``f_G`` are the geometry features the update block reads at that
iteration (IGEV-Stereo's combined geometry encoding volume sampled around the
current disparity: 162 channels at 1/4 resolution) and ``w`` in (0, 1) is a
per-pixel weight map.  ``tanh`` bounds the clip to ``(-m, m)`` and the weight
map stretches it by at most 1.5, so ``|delta| <= 1.5 m`` for every input.

The weight branch has exactly the layout and parameter names of the module
registered as ``unnet`` on the authors' SR-Stereo model (``layer1.0.*``,
``layer1.1.*``, ``conv3.*``), so ``StepwiseRegressionUnit.state_dict()`` is
interchangeable with the ``unnet.`` sub-dictionary of an SR-Stereo checkpoint.

Inference fast path
-------------------
In eval mode (the unit *and* all its BatchNorms in eval mode, running statistics
tracked) :meth:`StepwiseRegressionUnit.weight_map` runs a functional path instead
of the modules (what it costs and saves, measured: BENCHMARKS.md, "SRU overhead"):

* every BatchNorm is folded into the convolution before it,
  ``W' = W * s``, ``b' = (b - mu) * s + beta`` with
  ``s = gamma / sqrt(var + eps)``.  The folded weights are recomputed from the
  live parameters on every call (nothing is cached), so there is no cache to
  invalidate: optimiser steps, ``load_state_dict`` and ``.to()`` are seen
  immediately, and the state dict is untouched.  The folding is
  differentiable, so gradients still reach the parameters in eval mode.
* on CPU, when gradients are not needed (``torch.no_grad`` /
  ``torch.inference_mode``), outside ``torch.compile`` (the private NNPACK op
  has no fake-tensor kernel) and PyTorch was built with NNPACK, the 3x3
  convolutions of a batch of one image run NNPACK's Winograd kernels.  Winograd's
  transforms round differently: the convolution outputs differ from the direct
  ones by ~1e-5 relative, the weight map by ~1e-6.  Set
  ``sru.cpu_winograd = False`` to use the direct kernels.
* otherwise the folded weights go to ``F.conv2d`` as they are; the layout of
  the input (contiguous or channels-last) is left alone.

In train mode (also with BatchNorms frozen by ``.eval()`` on the BatchNorm
modules only, as SR-Stereo's ``freeze_bn`` does) the plain modules run.
"""
from __future__ import annotations

import functools
from typing import Tuple

import torch
import torch.nn.functional as F
from torch import nn

from stepreg import _checks
from stepreg.blocks import ResidualBlock

__all__ = ["StepwiseRegressionUnit", "range_control", "fold_batchnorm"]



def range_control(delta: torch.Tensor, weight_map: torch.Tensor, m: float = 2.0) -> torch.Tensor:
    """SR-Stereo's range-controlled disparity clip ``m * tanh(delta / m) * (1 + 0.5 * w)``.

    Args:
        delta: raw update of the update block, ``[B, 1, h, w]`` (disparity) or
            ``[B, 2, h, w]`` (RAFT-Stereo's flow-shaped update), any float
            dtype, in pixels at the update resolution (1/4 for IGEV-Stereo).
        weight_map: ``[B, 1, h, w]`` (broadcast over the channels of
            ``delta``) or the shape of ``delta``; values in ``[0, 1]``.
        m: half range of the clip before the weight stretch, pixels at the
            update resolution (the authors' ``xga_uncertain_aft_m``, 2 by
            default).  Must be > 0.

    Returns:
        float32 tensor of ``delta``'s shape, ``|out| <= 1.5 m`` for any
        ``delta`` (including +-inf) when ``weight_map`` is in ``[0, 1]``.

    Raises:
        ValueError: ``m`` not a positive finite number, or shapes that do not fit.

    Example:
        >>> import torch
        >>> delta = torch.tensor([-100.0, 0.0, 100.0]).reshape(1, 1, 1, 3)
        >>> range_control(delta, torch.ones(1, 1, 1, 3), m=2.0).flatten()   # bounded by 1.5 m
        tensor([-3.,  0.,  3.])
    """
    m = _checks.positive("m", m)
    if delta.dim() != 4 or delta.shape[1] not in (1, 2):
        raise ValueError(f"delta must be [B, 1, h, w] or [B, 2, h, w], got shape {tuple(delta.shape)}")
    if weight_map.dim() != 4 or weight_map.shape[1] not in (1, delta.shape[1]) or (
        weight_map.shape[0] != delta.shape[0] or weight_map.shape[2:] != delta.shape[2:]
    ):
        raise ValueError(
            f"weight_map must be [B, 1, h, w] or delta's shape {tuple(delta.shape)}, "
            f"got shape {tuple(weight_map.shape)}"
        )
    delta = delta.float()
    weight_map = weight_map.float()
    return m * torch.tanh(delta / m) * (1.0 + 0.5 * weight_map)


def fold_batchnorm(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``conv`` with the eval-mode ``bn`` that follows it folded in.

    ``bn(conv(x)) == F.conv2d(x, w, b, ...)`` to float32 rounding, for
    ``bn`` in eval mode (running statistics).  Differentiable in the
    parameters of both modules; float32.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> import torch.nn.functional as F
        >>> conv, bn = nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4).eval()
        >>> _ = bn.running_mean.uniform_(-1, 1)
        >>> _ = bn.running_var.uniform_(0.5, 2)
        >>> w, b = fold_batchnorm(conv, bn)
        >>> x = torch.randn(2, 3, 8, 8)
        >>> torch.allclose(F.conv2d(x, w, b, padding=1), bn(conv(x)), atol=1e-5)
        True
    """
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError(f"bn must track running statistics to be folded, got {bn!r}")
    scale = torch.rsqrt(bn.running_var.float() + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight.float()
    bias = conv.bias.float() if conv.bias is not None else torch.zeros_like(scale)
    bias = (bias - bn.running_mean.float()) * scale
    if bn.bias is not None:
        bias = bias + bn.bias.float()
    weight = conv.weight.float() * scale.reshape(-1, 1, 1, 1)
    return weight, bias


@functools.lru_cache(maxsize=1)
def _nnpack_usable() -> bool:
    """Whether NNPACK's 3x3 inference convolution works here (probed once, on CPU).

    ``torch._nnpack_available()`` also initialises NNPACK, which its
    convolution needs.  The probe compares it with ``F.conv2d`` on a small
    input so that a build where the private op misbehaves falls back to the
    direct kernels instead of giving wrong numbers.
    """
    op = getattr(torch, "_nnpack_spatial_convolution", None)
    available = getattr(torch, "_nnpack_available", None)
    if op is None or available is None:
        return False
    try:
        if not available():
            return False
        g = torch.Generator().manual_seed(0)
        x = torch.randn(1, 5, 7, 9, generator=g)
        w = torch.randn(3, 5, 3, 3, generator=g)
        b = torch.randn(3, generator=g)
        with torch.no_grad():
            ok = torch.allclose(op(x, w, b, [1, 1]), F.conv2d(x, w, b, padding=1), rtol=1e-4, atol=1e-4)
        return bool(ok)
    except Exception:  # any failure of the private op means "not usable"
        return False


class StepwiseRegressionUnit(nn.Module):
    """Range-controlled disparity update of SR-Stereo (weight branch = the authors' ``unnet``).

    Args:
        feature_channels: channels ``C`` of the geometry features ``f_G``
            (162 for IGEV-Stereo with the default 2 levels x radius 4 of the
            combined geometry encoding volume; RAFT-Stereo's correlation
            features have ``levels * (2 * radius + 1)``, e.g. 36).
        m: clip half range in pixels at the update resolution (default 2,
            the authors' ``--xga_uncertain_aft_m``).  Must be > 0.

    Submodules (names as upstream, 171,137 parameters for ``C = 162``):
        ``layer1 = Sequential(ResidualBlock(C, 64, "batch"), ResidualBlock(64, 32, "batch"))``,
        ``conv3 = Conv2d(32, 1, 1)``.

    Attributes:
        fuse_in_eval: run the BatchNorm-folded functional path in eval mode
            (default True; False runs the modules, e.g. to compare).
        cpu_winograd: use NNPACK's Winograd 3x3 kernels in the CPU inference
            path for a batch of one image, when available (default True; see the
            module docstring); larger batches use the direct kernels, which
            ``benchmarks/sru_overhead.py`` measured faster there.

    Shapes: ``features [B, C, h, w]``, ``delta [B, 1, h, w]`` or
    ``[B, 2, h, w]``; outputs float32.  Inputs of any float dtype are cast to
    float32 and the unit runs with autocast disabled, as upstream (where the
    ``unnet`` call sits outside the autocast region).

    Differences from the authors' code: their ``UnNet1.forward`` returns the
    pair ``(sigmoid(logits), logits)`` and the clip is written inline in the
    model's forward; here :meth:`weight_logits`, :meth:`weight_map` and
    :meth:`forward` (the clip) are separate, and the eval-mode fast path is
    new (numerically equal to float tolerance).  In ``core/srstereov1.py``
    the clip line sits inside the autocast block (so with mixed precision
    the raw update is half precision), in ``sr_stereo_v1.py`` outside it;
    here the clip is always computed in float32.

    Example:
        >>> import torch
        >>> sru = StepwiseRegressionUnit(feature_channels=8, m=2.0)
        >>> delta, features = 50 * torch.randn(2, 1, 6, 10), torch.randn(2, 8, 6, 10)
        >>> out = sru(delta, features)
        >>> out.shape, out.dtype, bool(out.abs().max() <= 1.5 * 2.0)
        (torch.Size([2, 1, 6, 10]), torch.float32, True)
        >>> sru.weight_map(features).shape
        torch.Size([2, 1, 6, 10])
    """

    def __init__(self, feature_channels: int = 162, m: float = 2.0) -> None:
        super().__init__()
        _checks.integer("feature_channels", feature_channels, low=1)
        self.feature_channels = feature_channels
        self.m = _checks.positive("m", m)
        self.layer1 = nn.Sequential(
            ResidualBlock(feature_channels, 64, "batch"),
            ResidualBlock(64, 32, "batch"),
        )
        self.conv3 = nn.Conv2d(32, 1, kernel_size=1)
        self.fuse_in_eval = True
        self.cpu_winograd = True
        # Probe NNPACK here, outside any compiled region, so forward only reads a bool.
        self._nnpack = _nnpack_usable()

    def extra_repr(self) -> str:
        return f"feature_channels={self.feature_channels}, m={self.m}"

    # ------------------------------------------------------------------ checks
    def _check_features(self, features: torch.Tensor) -> None:
        if features.dim() != 4 or features.shape[1] != self.feature_channels:
            raise ValueError(
                f"features must be [B, {self.feature_channels}, h, w], got shape {tuple(features.shape)}"
            )

    def _fast_path(self) -> bool:
        """True in eval mode with every BatchNorm using running statistics (and fusion not switched off)."""
        if self.training or not self.fuse_in_eval:
            return False
        for block in self.layer1:
            for bn in (block.norm1, block.norm2, block.norm3):
                if bn.training or bn.running_mean is None:
                    return False
        return True

    # ---------------------------------------------------------------- forward
    def _conv3x3(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """3x3, stride 1, zero padding 1 convolution for the eval fast path."""
        # NNPACK's Winograd kernels only where benchmarks/sru_overhead.py measured them faster than
        # the direct ones: the CPU, one image (batch 1; slower from batch 2 on, BENCHMARKS.md). The
        # NNPACK op has no fake-tensor kernel, so compiled graphs use the direct one.
        if (
            x.device.type == "cpu"
            and x.shape[0] == 1
            and self.cpu_winograd
            and self._nnpack
            and not torch.is_grad_enabled()
            and not torch.compiler.is_compiling()
        ):
            return torch._nnpack_spatial_convolution(x.contiguous(), weight, bias, [1, 1])
        return F.conv2d(x, weight, bias, padding=1)

    def _fused_logits(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.layer1:
            w1, b1 = fold_batchnorm(block.conv1, block.norm1)
            w2, b2 = fold_batchnorm(block.conv2, block.norm2)
            w3, b3 = fold_batchnorm(block.downsample[0], block.norm3)
            y = F.relu(self._conv3x3(x, w1, b1))
            y = F.relu(self._conv3x3(y, w2, b2))
            x = F.relu(F.conv2d(x, w3, b3) + y)
        return F.conv2d(x, self.conv3.weight.float(), self.conv3.bias.float())

    def weight_logits(self, features: torch.Tensor) -> torch.Tensor:
        """Logits ``conv3(layer1(f_G))`` of the weight map: ``[B, C, h, w] -> [B, 1, h, w]`` float32."""
        self._check_features(features)
        features = features.float()
        with torch.autocast(device_type=features.device.type, enabled=False):
            if self._fast_path():
                logits = self._fused_logits(features)
            else:
                logits = self.conv3(self.layer1(features))
        return logits

    def weight_map(self, features: torch.Tensor) -> torch.Tensor:
        """Weight map ``w = sigmoid(conv3(layer1(f_G)))``: ``[B, C, h, w] -> [B, 1, h, w]`` float32 in (0, 1)."""
        return torch.sigmoid(self.weight_logits(features))

    def forward(self, delta: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Range-controlled update ``m * tanh(delta / m) * (1 + 0.5 * w(features))``.

        Args:
            delta: ``[B, 1, h, w]`` or ``[B, 2, h, w]`` raw update (pixels at
                the features' resolution), any float dtype.
            features: ``[B, C, h, w]`` geometry features read by the update
                block at this iteration.

        Returns:
            float32 tensor of ``delta``'s shape with ``|out| <= 1.5 m``.
        """
        if delta.dim() != 4 or delta.shape[1] not in (1, 2):
            raise ValueError(f"delta must be [B, 1, h, w] or [B, 2, h, w], got shape {tuple(delta.shape)}")
        self._check_features(features)
        if delta.shape[0] != features.shape[0] or delta.shape[2:] != features.shape[2:]:
            raise ValueError(
                f"delta {tuple(delta.shape)} and features {tuple(features.shape)} must share batch and (h, w)"
            )
        return range_control(delta, self.weight_map(features), self.m)
