"""The model spec of IGEV-Stereo (see :mod:`stepreg.adapters.spec`): what the rest of
stepreg asks instead of branching on the name; registered as ``"igev_stereo"``."""
from __future__ import annotations

from typing import Optional

from torch import nn

from stepreg.losses import MODEL_DEFAULTS

from ..spec import ModelSpec, register_model
from .config import IGEVStereoConfig
from .model import IGEVStereo

__all__ = ["IGEVStereoSpec", "IGEV_STEREO"]


class IGEVStereoSpec(ModelSpec):
    """IGEV-Stereo (ours, upstream, and descendants with its structure: an
    ``update_block`` and the cost-volume aggregation ``cost_agg``): positive
    disparity; training returns ``(init_disp, list of full-resolution disparities)``;
    ``test_mode`` returns the final disparity. Inputs padded to multiples of 32."""

    name = "igev_stereo"
    title = "IGEV-Stereo"
    presets = ("default", "tiny")
    default_preset = "default"
    default_m = MODEL_DEFAULTS["igev_stereo"]["m"]
    max_disp = MODEL_DEFAULTS["igev_stereo"]["max_disp"]
    sign = 1.0
    output_sign = 1.0
    structure = ("update_block", "cost_agg")
    own_classes = (IGEVStereo,)
    edge_input = "init"
    train_defaults = dict(train_iters=22, batch_size=8, steps=200_000, crop=(320, 736))

    def build(self, preset: Optional[str] = None) -> nn.Module:
        return IGEVStereo(getattr(IGEVStereoConfig, self.check_preset(preset))())

    def multiple(self, model: nn.Module) -> int:
        return 32


#: The registered IGEV-Stereo family (its :class:`~stepreg.adapters.ModelSpec`), ``model_spec("igev_stereo")``.
IGEV_STEREO = register_model(IGEVStereoSpec())
