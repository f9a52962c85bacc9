"""Data layer of stepreg: file formats, benchmark readers, a procedural stereo set, augmentation
and padding. Images need Pillow, the photos and :func:`motorcycle` scikit-image (the ``data`` extra).
"""

from .augment import StereoAugmentor
from .datasets import ETH3D, KITTI, Middlebury, SceneFlow, motorcycle
from .io import read_edge_png, read_image, read_kitti_disp, read_pfm, write_image, write_kitti_disp, write_pfm
from .padding import InputPadder
from .synthetic import SyntheticStereo

__all__ = ["read_pfm", "write_pfm", "read_kitti_disp", "write_kitti_disp", "read_image", "write_image", "read_edge_png",
           "SceneFlow", "KITTI", "Middlebury", "ETH3D", "motorcycle", "SyntheticStereo", "StereoAugmentor",
           "InputPadder"]
