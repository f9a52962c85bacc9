"""IGEV-Stereo (Xu et al., CVPR 2023), checkpoint-compatible, in stepreg's own code.

One concept per module, as upstream's ``core/`` folder (gangweiX/IGEV, ``IGEV-Stereo``):

* :mod:`.config`: :class:`IGEVStereoConfig`, the architecture and its presets;
* :mod:`.mobilenetv2`: the MobileNetV2 trunk (no timm) and :func:`load_timm_mobilenetv2`;
* :mod:`.submodule`: the convolution blocks (``BasicConv``, ``BasicConvIN``, ...);
* :mod:`.extractor`: the matching features (:class:`Feature`) and the context encoder;
* :mod:`.cost_volume`: the group-wise correlation volume and its :class:`Hourglass`;
* :mod:`.disparity`: soft-argmin regression and the learned x4 upsampling;
* :mod:`.geometry`: the per-update lookup (:class:`CombinedGeoEncodingVolume`);
* :mod:`.update`: the refinement step (:class:`BasicMotionEncoder`, :class:`BasicMultiUpdateBlock`);
* :mod:`.model`: :class:`IGEVStereo`, the network (architecture and conventions there).

The context encoder and the GRUs are shared with RAFT-Stereo (:mod:`stepreg.adapters.common`).
"""
from torch import nn

from .config import IGEVStereoConfig
from .cost_volume import Hourglass, build_gwc_volume
from .disparity import context_upsample, disparity_regression
from .extractor import Feature, IGEVContextEncoder
from .geometry import CombinedGeoEncodingVolume
from .mobilenetv2 import load_timm_mobilenetv2
from .model import IGEVStereo
from .update import BasicMotionEncoder, BasicMultiUpdateBlock

__all__ = ["attach_sru", "IGEVStereoConfig", "IGEVStereo", "Feature", "Hourglass", "BasicMultiUpdateBlock",
           "BasicMotionEncoder", "CombinedGeoEncodingVolume", "IGEVContextEncoder", "build_gwc_volume",
           "disparity_regression", "context_upsample", "load_timm_mobilenetv2"]


def attach_sru(model: nn.Module, m: float = 2.0, after: int = 0):
    """Attach SR-Stereo's Stepwise Regression Unit to an IGEV-Stereo model (ours or
    an upstream object): ``model.sru`` reads the combined geometry features (162
    channels for the published architecture; SR-Stereo's ``unnet``) and
    range-controls every update's delta disparity to ``|Δ| ≤ 1.5·m`` (m = 2 in
    the paper); the first ``after`` updates of each forward pass stay
    unconstrained. Returns a handle whose ``remove()`` restores the original
    model. See :func:`stepreg.adapters.attach_sru`."""
    from ..sru import attach_sru as _attach

    return _attach(model, m=m, after=after)
