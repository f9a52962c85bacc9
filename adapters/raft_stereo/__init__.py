"""RAFT-Stereo (Lipson, Teed & Deng, 3DV 2021), checkpoint-compatible; see :mod:`.model`."""
from .model import (
    CORR_IMPLEMENTATIONS,
    AltCorrBlock1D,
    BasicMotionEncoder,
    BasicMultiUpdateBlock,
    CorrBlock1D,
    RAFTStereo,
    RAFTStereoConfig,
    attach_sru,
    strip_module_prefix,
)

__all__ = ["RAFTStereoConfig", "RAFTStereo", "BasicMotionEncoder", "BasicMultiUpdateBlock", "CorrBlock1D",
           "AltCorrBlock1D", "strip_module_prefix", "attach_sru", "CORR_IMPLEMENTATIONS"]
