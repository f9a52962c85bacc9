"""The model spec of IGEV-Stereo (see :mod:`stepreg.adapters.spec`): what the rest of
stepreg asks instead of branching on the name; registered as ``"igev_stereo"``."""
from __future__ import annotations

from typing import Any, List, Optional, Tuple

import torch
from torch import nn

from stepreg.losses import MODEL_DEFAULTS

from ..spec import ModelSpec, class_name_has, register_model
from .config import IGEVStereoConfig
from .model import IGEVStereo

__all__ = ["IGEVStereoSpec", "IGEV_STEREO"]


class IGEVStereoSpec(ModelSpec):
    """IGEV-Stereo (ours, upstream, and descendants with its structure): positive
    disparity; training returns ``(init_disp, list of full-resolution disparities)``;
    ``test_mode`` returns the final disparity. Inputs padded to multiples of 32."""

    name = "igev_stereo"
    title = "IGEV-Stereo"
    presets = ("default", "tiny")
    default_preset = "default"
    default_m = MODEL_DEFAULTS["igev_stereo"]["m"]
    max_disp = MODEL_DEFAULTS["igev_stereo"]["max_disp"]
    sign = 1.0
    edge_input = "init"
    train_defaults = dict(train_iters=22, batch_size=8, steps=200_000, crop=(320, 736))

    def build(self, preset: Optional[str] = None) -> nn.Module:
        return IGEVStereo(getattr(IGEVStereoConfig, self.check_preset(preset))())

    def matches(self, model: nn.Module) -> bool:
        return class_name_has(model, "igev")

    def multiple(self, model: nn.Module) -> int:
        return 32

    def training_outputs(self, output: Any) -> Tuple[Optional[torch.Tensor], List[torch.Tensor]]:
        init, preds = output
        return init, list(preds)

    def final_disparity(self, output: Any) -> torch.Tensor:
        return output


IGEV_STEREO = register_model(IGEVStereoSpec())
