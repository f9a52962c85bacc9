from pathlib import Path

import torch

from stepreg.blocks import ResidualBlock

DATA = Path(__file__).parent / "data"


def test_shared_norm3_counts_once():
    block = ResidualBlock(162, 64, "batch")
    assert block.norm3 is block.downsample[1]
    keys = list(block.state_dict())
    assert "norm3.weight" in keys and "downsample.1.weight" in keys
    n = sum(p.numel() for p in block.parameters())
    # conv1 + conv2 + norm1 + norm2 + norm3 + shortcut conv, norm3 counted once
    assert n == (162 * 9 * 64 + 64) + (64 * 9 * 64 + 64) + 3 * 128 + (162 * 64 + 64)


def test_identity_shortcut_has_no_downsample():
    block = ResidualBlock(32, 32, "instance")
    assert block.downsample is None
    x = torch.randn(1, 32, 8, 8)
    assert block(x).shape == x.shape
