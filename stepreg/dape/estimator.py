"""DAPE's edge estimator network (the authors' ``EENet1``)."""
from __future__ import annotations

import torch
from torch import nn

from stepreg import _checks
from stepreg.blocks import ResidualBlock

__all__ = ["EdgeEstimator", "ESTIMATOR_INPUTS", "scale_image"]

#: What the estimator reads: the authors' disparity + left image, or the left image alone
#: (the paper's Table VII ablation: does the edge signal come from the disparity?).
ESTIMATOR_INPUTS = ("rgb_disp", "rgb")


class EdgeEstimator(nn.Module):
    """DAPE's edge estimator (the authors' ``EENet1``, registered as ``edge_estimator``).

    ``layer1`` (a residual block on the disparity), ``cat`` with the image (disparity features
    first), ``layer2``, ``conv3``, sigmoid: 15,705 parameters, state-dict names as upstream.

    Inputs, as the authors': ``disp`` ``[B, 1, H, W]`` full-resolution positive disparity in pixels,
    *not* normalised; ``image`` ``[B, 3, H, W]`` the left image scaled to ``[-1, 1]``
    (:func:`scale_image`), not the raw 0..255 values. Returns ``[B, 1, H, W]`` float32 edge
    probabilities in ``[0, 1]``.

    ``inputs="rgb"`` (:data:`ESTIMATOR_INPUTS`): ``layer1 = ResidualBlock(3, 29, "batch")`` reads
    the image instead (16,285 parameters, the same state-dict names); ``forward`` still takes
    ``disp`` (checked, then unused), so both variants plug into the same code.

    Differences from upstream: ``forward`` returns only the edge map
    (upstream returns ``(edge, image)``); inputs are cast to float32 and the
    module runs with autocast disabled (upstream calls it outside autocast).

    Example:
        >>> import torch
        >>> estimator = EdgeEstimator().eval()
        >>> sum(p.numel() for p in estimator.parameters()), sum(p.numel() for p in EdgeEstimator("rgb").parameters())
        (15705, 16285)
        >>> disp, image = 40 * torch.rand(2, 1, 16, 32), 255 * torch.rand(2, 3, 16, 32)
        >>> edge = estimator(disp, scale_image(image))
        >>> edge.shape, edge.dtype, bool(((edge >= 0) & (edge <= 1)).all())
        (torch.Size([2, 1, 16, 32]), torch.float32, True)
    """

    def __init__(self, inputs: str = "rgb_disp") -> None:
        super().__init__()
        self.inputs = _checks.one_of("inputs", inputs, ESTIMATOR_INPUTS)
        self.layer1 = ResidualBlock(1 if inputs == "rgb_disp" else 3, 29, "batch")
        self.layer2 = ResidualBlock(32, 16, "batch")
        self.conv3 = nn.Conv2d(16, 1, kernel_size=1)

    def forward(self, disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        _checks.image_map("disp", disp)
        _checks.image_map("image", image, channels=3)
        if image.shape[0] != disp.shape[0] or image.shape[2:] != disp.shape[2:]:
            raise ValueError(
                f"image {tuple(image.shape)} and disp {tuple(disp.shape)} must share batch and (H, W)"
            )
        disp = disp.float()
        image = image.float()
        with torch.autocast(device_type=disp.device.type, enabled=False):
            feats = self.layer1(disp if self.inputs == "rgb_disp" else image)
            return torch.sigmoid(self.conv3(self.layer2(torch.cat([feats, image], dim=1))))


def scale_image(image: torch.Tensor) -> torch.Tensor:
    """An image in 0..255 scaled to the estimator's input range [-1, 1]:
    ``image / 127.5 - 1`` (float32).

    Example:
        >>> import torch
        >>> scale_image(torch.tensor([0.0, 127.5, 255.0]))
        tensor([-1.,  0.,  1.])
    """
    return image.float() / 127.5 - 1.0
