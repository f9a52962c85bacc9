"""IGEV-Stereo (Xu et al., CVPR 2023), checkpoint-compatible; see :mod:`.model`."""
from .model import (
    BasicMotionEncoder,
    BasicMultiUpdateBlock,
    CombinedGeoEncodingVolume,
    Feature,
    Hourglass,
    IGEVContextEncoder,
    IGEVStereo,
    IGEVStereoConfig,
    attach_sru,
    build_gwc_volume,
    context_upsample,
    disparity_regression,
    load_timm_mobilenetv2,
)

__all__ = ["attach_sru", "IGEVStereoConfig", "IGEVStereo", "Feature", "Hourglass", "BasicMultiUpdateBlock",
           "BasicMotionEncoder", "CombinedGeoEncodingVolume", "IGEVContextEncoder", "build_gwc_volume",
           "disparity_regression", "context_upsample", "load_timm_mobilenetv2"]
