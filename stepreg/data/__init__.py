"""Data layer of stepreg: file formats, benchmark readers, a procedural stereo
set, augmentation and padding.

Runtime dependencies are torch and numpy; reading/writing images needs
Pillow and :func:`motorcycle` needs scikit-image (both imported lazily, the
``data`` extra).
"""

from .augment import AugmentParams, PhotoParams, SparseStereoAugmentor, StereoAugmentor
from .datasets import ETH3D, KITTI, Middlebury, SceneFlow, StereoDataset, motorcycle, read_edge_map, sparsify_sample
from .io import (
    atomic_write,
    remove_stale_temporaries,
    read_edge_png,
    read_image,
    read_kitti_disp,
    read_pfm,
    read_png_raw,
    write_image,
    write_kitti_disp,
    write_pfm,
)
from .padding import InputPadder
from .synthetic import SOURCE_DOMAIN, TARGET_DOMAIN, VALIDATION_DOMAIN, SyntheticScene, SyntheticStereo

__all__ = [
    "atomic_write",
    "remove_stale_temporaries",
    "read_pfm",
    "write_pfm",
    "read_kitti_disp",
    "write_kitti_disp",
    "read_image",
    "write_image",
    "read_png_raw",
    "read_edge_png",
    "StereoDataset",
    "SceneFlow",
    "KITTI",
    "Middlebury",
    "ETH3D",
    "motorcycle",
    "read_edge_map",
    "sparsify_sample",
    "SyntheticStereo",
    "SyntheticScene",
    "SOURCE_DOMAIN",
    "TARGET_DOMAIN",
    "VALIDATION_DOMAIN",
    "StereoAugmentor",
    "SparseStereoAugmentor",
    "AugmentParams",
    "PhotoParams",
    "InputPadder",
]
