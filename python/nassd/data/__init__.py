"""Datasets, ground-truth normals, view selection, synthetic scenes and augmentation.

Every dataset yields the sample dict described in :mod:`nassd.data.sample`, with a fixed number
of source views, so ``torch.utils.data.DataLoader`` batches it with its default collate.
"""

from nassd.data.augment import Compose, PhotometricJitter, RandomScaleCrop, scale_and_crop
from nassd.data.demon import DemonDataset, read_scene
from nassd.data.kitti import Kitti2015Dataset, read_kitti_calibration
from nassd.data.normal_files import read_nas_normal, write_nas_normal
from nassd.data.normals import normals_from_depth
from nassd.data.sample import LABEL_PLANAR, LABEL_TEXTURELESS, check_sample, make_sample
from nassd.data.scannet import ScanNetDataset
from nassd.data.sceneflow import SceneFlowDataset
from nassd.data.synthetic.dataset import write_synthetic_dataset
from nassd.data.view_selection import baseline_angle_weight, select_source_views, view_score

__all__ = [
    "Compose", "DemonDataset", "Kitti2015Dataset", "LABEL_PLANAR", "LABEL_TEXTURELESS",
    "PhotometricJitter", "RandomScaleCrop", "ScanNetDataset", "SceneFlowDataset",
    "baseline_angle_weight", "check_sample", "make_sample", "normals_from_depth",
    "read_kitti_calibration", "read_nas_normal", "read_scene", "scale_and_crop",
    "select_source_views", "view_score", "write_nas_normal", "write_synthetic_dataset",
]
