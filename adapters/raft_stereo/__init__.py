"""RAFT-Stereo (Lipson, Teed & Deng, 3DV 2021), checkpoint-compatible, in stepreg's own code.

One concept per module, as upstream's ``core/`` folder (princeton-vl/RAFT-Stereo):

* :mod:`.config`: :class:`RAFTStereoConfig`, the architecture and its presets;
* :mod:`.corr`: the 1-D correlation lookups (:class:`CorrBlock1D`, :class:`AltCorrBlock1D`);
* :mod:`.update`: the refinement step (:class:`BasicMotionEncoder`, :class:`BasicMultiUpdateBlock`);
* :mod:`.flow`: the pixel grid and the flow upsampling;
* :mod:`.model`: :class:`RAFTStereo`, the network (sign convention and hook point there).

The encoders and GRUs are shared with IGEV-Stereo (:mod:`stepreg.adapters.common`).
"""
from torch import nn

from ..checkpoint import strip_module_prefix
from .config import CORR_IMPLEMENTATIONS, RAFTStereoConfig
from .corr import AltCorrBlock1D, CorrBlock1D
from .model import RAFTStereo
from .update import BasicMotionEncoder, BasicMultiUpdateBlock

__all__ = ["RAFTStereoConfig", "RAFTStereo", "BasicMotionEncoder", "BasicMultiUpdateBlock", "CorrBlock1D",
           "AltCorrBlock1D", "strip_module_prefix", "attach_sru", "CORR_IMPLEMENTATIONS"]


def attach_sru(model: nn.Module, m: float = 5.0, after: int = 0):
    """Attach SR-Stereo's Stepwise Regression Unit to a RAFT-Stereo model (ours or
    an upstream object): ``model.sru`` reads the correlation lookup
    (corr_levels·(2·corr_radius+1) channels) and range-controls every update's
    delta flow to ``|Δ| ≤ 1.5·m`` (m = 5 for RAFT-Stereo in the paper); the first
    ``after`` updates of each forward pass stay unconstrained. Returns a handle
    whose ``remove()`` restores the original model. See
    :func:`stepreg.adapters.attach_sru`."""
    from ..sru import attach_sru as _attach

    return _attach(model, m=m, after=after)
