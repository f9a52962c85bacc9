"""The model spec of RAFT-Stereo (see :mod:`stepreg.adapters.spec`): what the rest of
stepreg asks instead of branching on the name; registered as ``"raft_stereo"``."""
from __future__ import annotations

from typing import Optional, Tuple

from torch import nn

from stepreg.losses import MODEL_DEFAULTS

from ..spec import ModelSpec, config_of, register_model
from .config import RAFTStereoConfig, input_sizes
from .model import RAFTStereo

__all__ = ["RAFTStereoSpec", "RAFT_STEREO"]


class RAFTStereoSpec(ModelSpec):
    """RAFT-Stereo (ours, upstream, and descendants with its structure: an
    ``update_block`` and a context network ``cnet``, no cost-volume aggregation):
    iterates on flow = -disparity; training returns the list of full-resolution
    flows ``[B,1,H,W]``; ``test_mode`` returns ``(low-res flow [B,2,h,w], full-res flow)``."""

    name = "raft_stereo"
    title = "RAFT-Stereo"
    presets = ("sceneflow", "middlebury", "eth3d", "realtime", "instance_norm", "tiny")
    default_preset = "sceneflow"
    default_m = MODEL_DEFAULTS["raft_stereo"]["m"]
    max_disp = MODEL_DEFAULTS["raft_stereo"]["max_disp"]
    sign = -1.0
    output_sign = -1.0
    structure = ("update_block", "cnet")
    absent = ("cost_agg",)
    own_classes = (RAFTStereo,)
    edge_input = "final"
    train_defaults = dict(train_iters=16, batch_size=6, steps=100_000, crop=(320, 720))

    def build(self, preset: Optional[str] = None) -> nn.Module:
        return RAFTStereo(getattr(RAFTStereoConfig, self.check_preset(preset))())

    def multiple(self, model: nn.Module) -> int:
        """The stride of the coarsest GRU (:func:`~.config.input_sizes`)."""
        return input_sizes(config_of(model))[0]

    def min_size(self, model: nn.Module) -> Tuple[int, int]:
        """One multiple high, wide enough for the correlation pyramid (:func:`~.config.input_sizes`)."""
        return input_sizes(config_of(model))[1]


#: The registered RAFT-Stereo family (its :class:`~stepreg.adapters.ModelSpec`), ``model_spec("raft_stereo")``.
RAFT_STEREO = register_model(RAFTStereoSpec())
