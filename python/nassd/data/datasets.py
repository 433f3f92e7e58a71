"""Data sets by name for the command line, network-size samples, and reproducible sampling.

Training draws an endless, seeded stream of ``(epoch, index)`` keys (:class:`SampleStream`,
a ``DistributedSampler`` per epoch), and :class:`AugmentedDataset` seeds each sample's random
crop and jitter from ``(seed, epoch, index)``. So the data a step sees depends only on the seed
and the step — not on worker processes, not on a restart — which is what makes ``--resume``
continue exactly, and DDP ranks see disjoint parts of the same permutation.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator, Optional

import torch

from nassd.data import (Compose, DemonDataset, Kitti2015Dataset, PhotometricJitter,
                        RandomScaleCrop, ScanNetDataset, SceneFlowDataset)
from nassd.data.demon import scene_list
from nassd.data.resample import pad_sample, resize_sample
from nassd.data.scannet_pairs import NASScanNetDataset, nas_pair_list_path

STEREO_DATASETS = ("sceneflow", "kitti")


def demon_scenes(root: Path, split: str) -> list[Path]:
    """Scene folders of a DeMoN-layout root: those in ``<split>.txt``, else every sub-folder
    holding a ``cam.txt`` (as in a folder of samples), else the root itself if it is a scene."""
    if (root / f"{split}.txt").is_file():
        return scene_list(root, split)
    if (root / "cam.txt").is_file():
        return [root]
    scenes = sorted(p for p in root.iterdir() if (p / "cam.txt").is_file())
    if not scenes:
        raise FileNotFoundError(f"{root}: no {split}.txt and no scene folders (with cam.txt)")
    return scenes


def build_dataset(name: str, path: str | Path, split: str = "train",
                  num_sources: Optional[int] = 2, transform=None,
                  require_normals: bool = False,
                  normal_decoding: str = "camera") -> torch.utils.data.Dataset:
    """The data set ``name`` (config.DATASETS) at ``path``; a missing path is named in the error.

    ``synthetic`` and ``demon`` read the DeMoN layout (``nassd synth`` writes it) with NAS
    normals where present; ``scannet`` takes a folder of SensReader scene folders, or the NAS
    release's ``scannet/`` folder when it holds the split's pair list (``new_orders``,
    :mod:`~nassd.data.scannet_pairs`);
    ``sceneflow`` the root holding ``frames_finalpass`` (``split`` selects ``TRAIN``/``TEST``);
    ``kitti`` the 2015 ``training`` folder. ``require_normals``: every sample must carry
    normals (only the DeMoN-layout readers and the NAS release's ScanNet have any). Each data set's
    ``samples_with_normals`` says how many do. ``normal_decoding``: how normal files are decoded
    (:func:`~nassd.data.normal_files.read_nas_normal`).
    """
    if not str(path):
        raise ValueError(f"dataset {name!r} needs a path (--data-path)")
    root = Path(path)
    if not root.exists():
        hint = f" (write one with: nassd synth {root} --scenes 20)" if name == "synthetic" else ""
        raise FileNotFoundError(f"--data-path {root}: no such folder for dataset {name!r}{hint}")
    if name in ("synthetic", "demon"):
        return DemonDataset(demon_scenes(root, split), num_sources=num_sources,
                            transform=transform, require_normals=require_normals,
                            normal_decoding=normal_decoding)
    if name == "scannet" and nas_pair_list_path(root, split).is_file():
        return NASScanNetDataset(root, split, transform=transform,
                                 normal_decoding=normal_decoding, require_normals=require_normals)
    if require_normals:
        raise ValueError(f"--require-normals: data set {name!r} has no normal files "
                         "(only the DeMoN layout and the NAS release's ScanNet carry normals)")
    if name == "scannet":
        scenes = sorted(p for p in root.iterdir() if (p / "color").is_dir())
        if not scenes:
            raise FileNotFoundError(f"--data-path {root}: no ScanNet scene folders (with color/)")
        return ScanNetDataset(scenes, num_sources=num_sources or 2, transform=transform)
    if name == "sceneflow":
        return SceneFlowDataset(root, subset=split.upper() if split in ("train", "test") else split,
                                transform=transform)
    if name == "kitti":
        return Kitti2015Dataset(root, transform=transform)
    raise ValueError(f"unknown dataset {name!r}")


def network_size(height: int, width: int, multiple: int = 4,
                 max_size: Optional[tuple[int, int]] = None) -> tuple[int, int]:
    """The input size for an image: ``max_size`` if given, else rounded down to ``multiple``."""
    if max_size is not None:
        return tuple(max_size)
    return height - height % multiple, width - width % multiple


def padded_size(height: int, width: int, multiple: int = 4) -> tuple[int, int]:
    """The smallest size of multiples of ``multiple`` that holds an image of (height, width)."""
    return -(-height // multiple) * multiple, -(-width // multiple) * multiple


class ResizedDataset(torch.utils.data.Dataset):
    """Samples brought to a size the network accepts.

    With ``size`` every sample is resized to it (resample.py; scores are then those of the
    resized grid). Without, every view is padded at the bottom and right to multiples of 4
    with no ground truth in the padding (:func:`~nassd.data.resample.pad_sample`), so the
    network predicts at the native resolution and metrics are those of the original pixel grid
    (the benchmarks' protocol, e.g. KITTI's 1242x375 is predicted at 1244x376).
    """

    def __init__(self, base: torch.utils.data.Dataset, size: Optional[tuple[int, int]] = None):
        self.base, self.size = base, size

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        sample = self.base[index]
        if self.size is not None:
            return resize_sample(sample, self.size)
        return pad_sample(sample, padded_size(*sample["ref_image"].shape[-2:]))


def describe_sample(dataset, index: int) -> Optional[str]:
    """"SCENE, frame F" of sample ``index`` of a DeMoN-layout data set (synthetic or DeMoN,
    also inside :class:`ResizedDataset`), for a figure's title; None for other data sets."""
    while isinstance(dataset, ResizedDataset):
        dataset = dataset.base
    if not isinstance(dataset, DemonDataset):
        return None
    scene, ref, _ = dataset.samples[index]
    return f"{scene.path.name}, frame {scene.frames[ref]}"


class AugmentedDataset(torch.utils.data.Dataset):
    """Training samples keyed by ``(epoch, index)``, augmented with a generator seeded by
    ``(seed, epoch, index)``; every sample gets its ``index`` and ``epoch`` as tensors.

    Without a crop the samples are brought to multiples of 4 (:func:`network_size`).
    """

    def __init__(self, base: torch.utils.data.Dataset, seed: int,
                 crop: Optional[tuple[int, int]] = None,
                 scale_range: tuple[float, float] = (1.0, 1.25), jitter: bool = True):
        self.base, self.seed, self.crop = base, seed, crop
        self.scale_range, self.jitter = tuple(scale_range), jitter

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        epoch, index = key
        sample = self.base[index]
        generator = torch.Generator().manual_seed(_mix(self.seed, epoch, index))
        transforms = []
        if self.crop is not None:
            transforms.append(RandomScaleCrop(tuple(self.crop), self.scale_range, generator))
        if self.jitter:
            transforms.append(PhotometricJitter(generator=generator))
        with _one_thread():
            sample = Compose(*transforms)(sample)
            sample = resize_sample(sample, network_size(*sample["ref_image"].shape[-2:]))
        return {**sample, "index": torch.tensor(index), "epoch": torch.tensor(epoch)}


@contextlib.contextmanager
def _one_thread():
    """Resampling on one thread, as in a DataLoader worker: torch's bilinear interpolation rounds
    differently with other thread counts, and the data must not depend on ``--workers``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class SampleStream(torch.utils.data.Sampler):
    """An endless stream of ``(epoch, index)`` keys for one rank, starting after ``skip`` keys.

    Epoch e is ``DistributedSampler(shuffle=True, seed=seed)`` after ``set_epoch(e)``: one
    permutation shared by the ranks, rank r taking every ``world``-th index from r.
    """

    def __init__(self, size: int, seed: int, rank: int = 0, world: int = 1, skip: int = 0):
        if size < 1:
            raise ValueError("the training data set is empty")
        self.size, self.seed, self.rank, self.world, self.skip = size, seed, rank, world, skip
        self.sampler = torch.utils.data.DistributedSampler(
            range(size), num_replicas=world, rank=rank, shuffle=True, seed=seed)
        self.per_epoch = len(self.sampler)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, offset = divmod(self.skip, self.per_epoch)
        while True:
            self.sampler.set_epoch(epoch)
            for index in list(self.sampler)[offset:]:
                yield epoch, index
            epoch, offset = epoch + 1, 0


def _mix(*values: int) -> int:
    """One 63-bit seed from several integers (a splitmix-style hash, so nearby keys differ)."""
    state = 0x9E3779B97F4A7C15
    for value in values:
        state = (state ^ (int(value) + 0x9E3779B97F4A7C15 + (state << 6) + (state >> 2)))
        state &= (1 << 64) - 1
    return state & ((1 << 63) - 1)
