"""Datasets, ground-truth normals, view selection, synthetic scenes and augmentation.

Every dataset yields the sample dict described in :mod:`nassd.data.sample`, with a fixed number
of source views, so ``torch.utils.data.DataLoader`` batches it with its default collate.
"""

from .augment import Compose, PhotometricJitter, RandomScaleCrop, scale_and_crop
from .demon import DemonDataset, read_scene
from .kitti import Kitti2015Dataset, read_kitti_calibration
from .normal_files import read_nas_normal, write_nas_normal
from .normals import normals_from_depth
from .sample import LABEL_PLANAR, LABEL_TEXTURELESS, check_sample, make_sample
from .scannet import ScanNetDataset
from .sceneflow import SceneFlowDataset
from .synthetic import write_synthetic_dataset
from .view_selection import baseline_angle_weight, select_source_views, view_score

__all__ = [
    "Compose", "DemonDataset", "Kitti2015Dataset", "LABEL_PLANAR", "LABEL_TEXTURELESS",
    "PhotometricJitter", "RandomScaleCrop", "ScanNetDataset", "SceneFlowDataset",
    "baseline_angle_weight", "check_sample", "make_sample", "normals_from_depth",
    "read_kitti_calibration", "read_nas_normal", "read_scene", "scale_and_crop",
    "select_source_views", "view_score", "write_nas_normal", "write_synthetic_dataset",
]
