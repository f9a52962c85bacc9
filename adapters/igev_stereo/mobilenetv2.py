"""MobileNetV2 trunk with timm-compatible parameter names, without timm.

IGEV-Stereo's feature extractor is the first six stages of timm's
``mobilenetv2_100`` (ImageNet MobileNetV2, width 1.0).  Upstream builds it with
``timm.create_model(...)`` and reads ``model.act1``, an attribute that current
timm releases no longer have (timm folded the activation into ``bn1``, a
``BatchNormAct2d``).  This module writes the same network itself so that

* the parameter names are those of IGEV-Stereo's published checkpoints
  (``conv_stem``, ``bn1``, ``block0`` ... ``block4``, each block with timm's
  ``conv_pw`` / ``conv_dw`` / ``conv_pwl`` / ``bn1`` / ``bn2`` / ``bn3``), and
* a timm ImageNet state dict (keys ``conv_stem.*``, ``bn1.*``,
  ``blocks.<stage>.<block>.*``) can be copied in with
  :func:`load_timm_mobilenetv2`, whatever timm version produced it.

Architecture (timm's ``mobilenetv2_100`` arch string, one row per stage)::

    stage  type  repeats  stride  expansion  out channels   grouped as
    stem   conv3x3  1       2        -          32          conv_stem, bn1
    0      ds       1       1        1          16          block0.0
    1      ir       2       2        6          24          block1.0
    2      ir       3       2        6          32          block2.0
    3      ir       4       2        6          64          block3.0
    4      ir       3       1        6          96          block3.1
    5      ir       3       2        6          160         block4.0
    6      ir       1       1        6          320         (unused by IGEV)

``ds`` = depthwise-separable block (3x3 depthwise -> BN -> ReLU6 -> 1x1 -> BN),
``ir`` = inverted residual (1x1 expand -> BN -> ReLU6 -> 3x3 depthwise (stride)
-> BN -> ReLU6 -> 1x1 project -> BN), with an identity shortcut whenever the
stride is 1 and the channel count is unchanged.  All convolutions are bias-free
with symmetric padding ``k // 2`` (timm's default ``pad_type=''``); every
BatchNorm has PyTorch's defaults (eps 1e-5, momentum 0.1).  The grouping of the
stages into ``block0`` ... ``block4`` is IGEV-Stereo's (``layers = [1, 2, 3, 5,
6]`` cut points over timm's ``blocks``): one group per output resolution 1/2,
1/4, 1/8, 1/16, 1/32.

A ``width_multiplier`` other than 1 scales every channel count with timm's
rounding rule (multiples of 8, never more than 10% below the exact value), the
rule behind timm's ``mobilenetv2_050`` / ``_140`` variants; only the 1.0 layout
is checked against a published checkpoint.
"""
from __future__ import annotations

from typing import Iterable, Mapping, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "MOBILENETV2_STAGES",
    "BatchNormReLU6",
    "DepthwiseSeparableBlock",
    "InvertedResidualBlock",
    "MobileNetV2Trunk",
    "TimmLoadReport",
    "load_timm_mobilenetv2",
    "make_divisible",
    "timm_key_to_trunk_key",
    "trunk_channels",
]

#: ``(block type, repeats, first stride, expansion ratio, output channels)`` for
#: timm's MobileNetV2 stages 0-5 (stage 6, 320 channels, is not used by IGEV).
MOBILENETV2_STAGES: tuple[tuple[str, int, int, int, int], ...] = (
    ("ds", 1, 1, 1, 16),
    ("ir", 2, 2, 6, 24),
    ("ir", 3, 2, 6, 32),
    ("ir", 4, 2, 6, 64),
    ("ir", 3, 1, 6, 96),
    ("ir", 3, 2, 6, 160),
)

#: timm stage index -> (IGEV group name, index inside the group).
_STAGE_TO_GROUP: dict[int, tuple[str, int]] = {
    0: ("block0", 0),
    1: ("block1", 0),
    2: ("block2", 0),
    3: ("block3", 0),
    4: ("block3", 1),
    5: ("block4", 0),
}

_STEM_CHANNELS = 32


def make_divisible(value: float, divisor: int = 8) -> int:
    """Round a channel count to a multiple of ``divisor`` as timm does.

    Rounds to the nearest multiple (at least ``divisor``) and adds one more
    ``divisor`` if that fell more than 10% below ``value``.
    """
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


def _scale(channels: int, width_multiplier: float) -> int:
    return channels if width_multiplier == 1.0 else make_divisible(channels * width_multiplier)


def trunk_channels(width_multiplier: float = 1.0) -> tuple[int, int, int, int, int]:
    """Output channels of ``block0`` ... ``block4`` for a width multiplier.

    ``(16, 24, 32, 96, 160)`` at 1.0, ``(8, 16, 16, 48, 80)`` at 0.5.
    """
    outs = [_scale(stage[4], width_multiplier) for stage in MOBILENETV2_STAGES]
    return (outs[0], outs[1], outs[2], outs[4], outs[5])


class BatchNormReLU6(nn.BatchNorm2d):
    """BatchNorm2d optionally followed by ReLU6, under BatchNorm's own names.

    timm's ``BatchNormAct2d`` equivalent: the state dict holds exactly the keys
    of an ``nn.BatchNorm2d`` (``weight``, ``bias``, ``running_mean``,
    ``running_var``, ``num_batches_tracked``).
    """

    def __init__(self, num_features: int, apply_act: bool = True) -> None:
        super().__init__(num_features)
        self.apply_act = apply_act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = super().forward(x)
        return F.relu6(x) if self.apply_act else x


def _conv(in_ch: int, out_ch: int, kernel: int, stride: int = 1, groups: int = 1) -> nn.Conv2d:
    """Bias-free convolution with timm's default symmetric padding."""
    return nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, groups=groups, bias=False)


class DepthwiseSeparableBlock(nn.Module):
    """timm ``DepthwiseSeparableConv`` (MobileNetV2 stage 0).

    ``conv_dw`` (3x3 depthwise, stride) -> ``bn1`` + ReLU6 -> ``conv_pw`` (1x1)
    -> ``bn2`` (no activation), plus the input when stride 1 and C_in == C_out.

    Shape: ``[B, C_in, H, W] -> [B, C_out, H / stride, W / stride]``.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.has_skip = stride == 1 and in_ch == out_ch
        self.conv_dw = _conv(in_ch, in_ch, 3, stride=stride, groups=in_ch)
        self.bn1 = BatchNormReLU6(in_ch)
        self.conv_pw = _conv(in_ch, out_ch, 1)
        self.bn2 = BatchNormReLU6(out_ch, apply_act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv_pw(self.bn1(self.conv_dw(x))))
        return y + x if self.has_skip else y


class InvertedResidualBlock(nn.Module):
    """timm ``InvertedResidual`` without squeeze-excitation (MobileNetV2 stages 1+).

    ``conv_pw`` (1x1 expand to ``C_in * expansion``) -> ``bn1`` + ReLU6 ->
    ``conv_dw`` (3x3 depthwise, stride) -> ``bn2`` + ReLU6 -> ``conv_pwl`` (1x1
    linear projection) -> ``bn3`` (no activation), plus the input when stride 1
    and C_in == C_out.

    Shape: ``[B, C_in, H, W] -> [B, C_out, H / stride, W / stride]``.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, expansion: int = 6) -> None:
        super().__init__()
        mid_ch = make_divisible(in_ch * expansion)
        self.has_skip = stride == 1 and in_ch == out_ch
        self.conv_pw = _conv(in_ch, mid_ch, 1)
        self.bn1 = BatchNormReLU6(mid_ch)
        self.conv_dw = _conv(mid_ch, mid_ch, 3, stride=stride, groups=mid_ch)
        self.bn2 = BatchNormReLU6(mid_ch)
        self.conv_pwl = _conv(mid_ch, out_ch, 1)
        self.bn3 = BatchNormReLU6(out_ch, apply_act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn1(self.conv_pw(x))
        y = self.bn2(self.conv_dw(y))
        y = self.bn3(self.conv_pwl(y))
        return y + x if self.has_skip else y


class MobileNetV2Trunk(nn.Module):
    """MobileNetV2 stem + stages 0-5, grouped by output resolution (IGEV layout).

    Args:
        width_multiplier: channel multiplier (1.0 = timm ``mobilenetv2_100``,
            the backbone of every published IGEV-Stereo checkpoint).

    Attributes:
        channels: output channels of ``block0`` ... ``block4`` (strides 2, 4, 8,
            16, 32); ``(16, 24, 32, 96, 160)`` at width 1.0.

    :meth:`forward_pyramid` maps ``[B, 3, H, W]`` (any normalisation; IGEV
    feeds images scaled to [-1, 1]) to the five group outputs
    ``[B, channels[i], H / 2**(i+1), W / 2**(i+1)]`` (sizes rounded up for odd
    sides, as a stride-2 3x3 convolution with padding 1 does).
    """

    def __init__(self, width_multiplier: float = 1.0) -> None:
        super().__init__()
        if not width_multiplier > 0:
            raise ValueError(f"width_multiplier must be > 0, got {width_multiplier!r}")
        self.width_multiplier = float(width_multiplier)
        stem_ch = _scale(_STEM_CHANNELS, self.width_multiplier)
        self.conv_stem = _conv(3, stem_ch, 3, stride=2)
        self.bn1 = BatchNormReLU6(stem_ch)

        groups: dict[str, list[nn.Module]] = {}
        in_ch = stem_ch
        for stage_idx, (kind, repeats, stride, expansion, out_ch) in enumerate(MOBILENETV2_STAGES):
            out_ch = _scale(out_ch, self.width_multiplier)
            blocks: list[nn.Module] = []
            for i in range(repeats):
                s = stride if i == 0 else 1
                if kind == "ds":
                    blocks.append(DepthwiseSeparableBlock(in_ch, out_ch, s))
                else:
                    blocks.append(InvertedResidualBlock(in_ch, out_ch, s, expansion))
                in_ch = out_ch
            group, _ = _STAGE_TO_GROUP[stage_idx]
            groups.setdefault(group, []).append(nn.Sequential(*blocks))

        self.block0 = nn.Sequential(*groups["block0"])
        self.block1 = nn.Sequential(*groups["block1"])
        self.block2 = nn.Sequential(*groups["block2"])
        self.block3 = nn.Sequential(*groups["block3"])
        self.block4 = nn.Sequential(*groups["block4"])
        self.channels: tuple[int, int, int, int, int] = trunk_channels(self.width_multiplier)

    def forward_pyramid(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Features at strides 2, 4, 8, 16 and 32 (see the class docstring)."""
        x = self.bn1(self.conv_stem(x))
        x2 = self.block0(x)
        x4 = self.block1(x2)
        x8 = self.block2(x4)
        x16 = self.block3(x8)
        x32 = self.block4(x16)
        return [x2, x4, x8, x16, x32]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.forward_pyramid(x)


# ---------------------------------------------------------------------------
# Loading timm ImageNet weights
# ---------------------------------------------------------------------------

#: timm keys outside the trunk that the loader skips.
_TIMM_IGNORED_PREFIXES = ("conv_head.", "bn2.", "classifier.", "global_pool.")
#: State-dict prefixes of the trunk itself.
_TRUNK_PREFIXES = ("conv_stem.", "bn1.", "block0.", "block1.", "block2.", "block3.", "block4.")


def timm_key_to_trunk_key(key: str) -> str | None:
    """Name of a timm ``mobilenetv2_*`` state-dict key on :class:`MobileNetV2Trunk`.

    ``conv_stem.*`` and ``bn1.*`` keep their names; ``blocks.<s>.<j>.<rest>``
    becomes ``<group>.<k>.<j>.<rest>`` with (group, k) from IGEV's grouping of
    stages 0-5.  Returns ``None`` for keys the trunk has no counterpart of
    (stage 6, ``conv_head``, ``bn2``, ``classifier``).

    >>> timm_key_to_trunk_key("blocks.4.2.conv_pwl.weight")
    'block3.1.2.conv_pwl.weight'
    """
    if key.startswith(("conv_stem.", "bn1.")):
        return key
    if key.startswith("blocks."):
        parts = key.split(".", 3)
        if len(parts) == 4 and parts[1].isdigit():
            target = _STAGE_TO_GROUP.get(int(parts[1]))
            if target is not None:
                group, sub = target
                return f"{group}.{sub}.{parts[2]}.{parts[3]}"
    return None


class TimmLoadReport(NamedTuple):
    """What :func:`load_timm_mobilenetv2` did: trunk keys written, timm keys skipped."""

    loaded: list[str]
    ignored: list[str]


def _find_trunk(backbone_or_model: nn.Module) -> MobileNetV2Trunk:
    if isinstance(backbone_or_model, MobileNetV2Trunk):
        return backbone_or_model
    feature = getattr(backbone_or_model, "feature", None)
    if isinstance(feature, MobileNetV2Trunk):
        return feature
    raise TypeError(
        "expected a MobileNetV2Trunk (e.g. IGEV's Feature) or a model with a `.feature` trunk, "
        f"got {type(backbone_or_model).__name__}"
    )


def load_timm_mobilenetv2(
    backbone_or_model: nn.Module, state_dict: Mapping[str, torch.Tensor]
) -> TimmLoadReport:
    """Copy a timm ``mobilenetv2_100`` state dict into a MobileNetV2 trunk.

    This is what upstream IGEV-Stereo gets from ``timm.create_model(
    'mobilenetv2_100', pretrained=True)`` before training, without importing
    timm.  Obtain the state dict however you like (e.g. ``timm`` elsewhere, or
    the ``pytorch_model.bin`` / ``.safetensors`` of ``timm/mobilenetv2_100.ra_in1k``)
    and pass it here.

    Args:
        backbone_or_model: a :class:`MobileNetV2Trunk` (IGEV's ``Feature`` is
            one) or a model whose ``.feature`` attribute is one (``IGEVStereo``).
        state_dict: timm keys ``conv_stem.*``, ``bn1.*``, ``blocks.<s>.<j>.*``;
            an optional leading ``module.`` (DataParallel) is stripped.  Keys of
            stage 6, ``conv_head``, ``bn2`` and ``classifier`` are ignored.

    Returns:
        :class:`TimmLoadReport` with the trunk keys written and the timm keys
        ignored.

    Raises:
        TypeError: ``backbone_or_model`` holds no trunk.
        KeyError: a trunk tensor has no counterpart in ``state_dict`` or a timm
            key is not a MobileNetV2 key.
        ValueError: shapes differ (e.g. another width multiplier).
    """
    trunk = _find_trunk(backbone_or_model)
    # Only the trunk's own tensors: a subclass (IGEV's Feature) adds decoder layers.
    own = {k: v for k, v in trunk.state_dict().items() if k.startswith(_TRUNK_PREFIXES)}
    updates: dict[str, torch.Tensor] = {}
    ignored: list[str] = []
    unknown: list[str] = []
    for raw_key, value in state_dict.items():
        key = raw_key[len("module."):] if raw_key.startswith("module.") else raw_key
        target = timm_key_to_trunk_key(key)
        if target is None:
            if key.startswith(_TIMM_IGNORED_PREFIXES) or key.startswith("blocks."):
                ignored.append(raw_key)
            else:
                unknown.append(raw_key)
            continue
        if target not in own:
            unknown.append(raw_key)
            continue
        if tuple(value.shape) != tuple(own[target].shape):
            raise ValueError(
                f"shape mismatch for {raw_key!r} -> {target!r}: "
                f"{tuple(value.shape)} vs {tuple(own[target].shape)}"
            )
        updates[target] = value
    if unknown:
        raise KeyError(f"not MobileNetV2 trunk keys: {_preview(unknown)}")
    missing = [k for k in own if k not in updates]
    if missing:
        raise KeyError(f"state dict lacks trunk tensors: {_preview(missing)}")
    with torch.no_grad():
        for key, value in updates.items():
            own[key].copy_(value)
    return TimmLoadReport(loaded=list(updates), ignored=ignored)


def _preview(keys: Iterable[str], n: int = 5) -> str:
    keys = list(keys)
    head = ", ".join(repr(k) for k in keys[:n])
    return head + (f" ... ({len(keys)} in all)" if len(keys) > n else "")
