"""The model spec of RAFT-Stereo (see :mod:`stepreg.adapters.spec`): what the rest of
stepreg asks instead of branching on the name; registered as ``"raft_stereo"``."""
from __future__ import annotations

from typing import Any, List, Optional, Tuple

import torch
from torch import nn

from stepreg.losses import MODEL_DEFAULTS

from ..spec import ModelSpec, class_name_has, config_of, register_model
from .config import RAFTStereoConfig
from .model import RAFTStereo

__all__ = ["RAFTStereoSpec", "RAFT_STEREO"]


class RAFTStereoSpec(ModelSpec):
    """RAFT-Stereo (ours, upstream, and descendants with its structure): predicts
    flow = -disparity; training returns the list of full-resolution flows
    ``[B,1,H,W]``; ``test_mode`` returns ``(low-res flow [B,2,h,w], full-res flow)``."""

    name = "raft_stereo"
    title = "RAFT-Stereo"
    presets = ("sceneflow", "middlebury", "eth3d", "realtime", "instance_norm", "tiny")
    default_preset = "sceneflow"
    default_m = MODEL_DEFAULTS["raft_stereo"]["m"]
    max_disp = MODEL_DEFAULTS["raft_stereo"]["max_disp"]
    sign = -1.0
    edge_input = "final"
    train_defaults = dict(train_iters=16, batch_size=6, steps=100_000, crop=(320, 720))

    def build(self, preset: Optional[str] = None) -> nn.Module:
        return RAFTStereo(getattr(RAFTStereoConfig, self.check_preset(preset))())

    def matches(self, model: nn.Module) -> bool:
        return class_name_has(model, "raft", unless=("igev",))

    def multiple(self, model: nn.Module) -> int:
        """The stride of the coarsest GRU, ``2 ** (n_downsample + n_gru_layers - 1)``."""
        cfg = config_of(model)
        return 2 ** (int(getattr(cfg, "n_downsample", 2)) + int(getattr(cfg, "n_gru_layers", 3)) - 1)

    def training_outputs(self, output: Any) -> Tuple[Optional[torch.Tensor], List[torch.Tensor]]:
        return None, [-p for p in output]

    def final_disparity(self, output: Any) -> torch.Tensor:
        return -output[1][:, :1]


RAFT_STEREO = register_model(RAFTStereoSpec())
