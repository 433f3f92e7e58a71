import argparse
import shutil

import numpy as np
import pytest

from data_helpers import angle_degrees, smooth_interior
from nassd.commands.data import add_prepare_normals_parser, add_synth_parser
from nassd.data.datasets import build_dataset
from nassd.data.demon import DemonDataset
from nassd.data.synthetic.dataset import write_synthetic_dataset


def parser():
    p = argparse.ArgumentParser(prog="nassd")
    sub = p.add_subparsers(required=True)
    add_synth_parser(sub)
    add_prepare_normals_parser(sub)
    return p


def test_synth_then_prepare_normals(tmp_path):
    out = tmp_path / "data"
    args = parser().parse_args(["synth", str(out), "--scenes", "2", "--views", "2",
                                "--height", "48", "--width", "64", "--seed", "3"])
    args.func(args)
    assert (out / "train.txt").read_text().split() == ["scene_00000"]
    assert sorted(p.name for p in (out / "scene_00001").glob("*.png")) == ["0000.png", "0001.png"]
    exact = DemonDataset(out, "test")[0]["normal"]

    normal_file = out / "new_normals" / "scene_00001" / "0000_normal.npy"
    before = normal_file.read_bytes()
    args = parser().parse_args(["prepare-normals", str(out)])
    args.func(args)
    assert normal_file.read_bytes() == before, "existing normals are kept without --overwrite"

    args = parser().parse_args(["prepare-normals", str(out), "--window", "5", "--overwrite"])
    assert args.window == 5
    args.func(args)
    assert normal_file.read_bytes() != before
    fitted = np.load(normal_file)
    assert fitted.dtype == np.float16 and fitted.shape == (48, 64, 3)
    sample = DemonDataset(out, "test")[0]
    interior = smooth_interior(sample["depth"], exact, window=5)
    assert interior.sum() > 1000
    assert angle_degrees(sample["normal"], exact)[interior].mean() < 1.0


def run(*argv):
    args = parser().parse_args([str(a) for a in argv])
    args.func(args)


def test_prepare_normals_on_a_folder_of_samples(tmp_path):
    # data/demon_samples has scene folders and no train.txt / test.txt: the readers take every
    # folder with a cam.txt, and so does prepare-normals
    out = tmp_path / "data"
    write_synthetic_dataset(out, num_scenes=2, views_per_scene=2, height=48, width=64, seed=3)
    samples = tmp_path / "samples"
    for scene in ("scene_00000", "scene_00001"):
        shutil.copytree(out / scene, samples / scene)
    (samples / "notes").mkdir()                       # no cam.txt: not a scene
    run("prepare-normals", samples)
    written = sorted(p.relative_to(samples).as_posix() for p in samples.rglob("*_normal.npy"))
    assert written == [f"new_normals/scene_0000{s}/000{f}_normal.npy" for s in (0, 1)
                       for f in (0, 1)]
    assert build_dataset("demon", samples, "test", 1).samples_with_normals == 4
    with pytest.raises(FileNotFoundError, match="no scene folders"):
        run("prepare-normals", samples / "notes")


def test_synth_photo_textures_match_the_library(tmp_path):
    args = parser().parse_args(["synth", str(tmp_path / "cli"), "--scenes", "1", "--views", "2",
                                "--height", "48", "--width", "64", "--seed", "4",
                                "--textures", "photo"])
    args.func(args)
    write_synthetic_dataset(tmp_path / "lib", 1, 2, 48, 64, seed=4, textures="photo")
    for name in ("0000.png", "0001.npy", "poses.txt", "cam.txt"):
        assert (tmp_path / "cli" / "scene_00000" / name).read_bytes() == \
            (tmp_path / "lib" / "scene_00000" / name).read_bytes()


def test_prepare_normals_writes_nothing_outside_the_data_set(tmp_path):
    import pytest

    out = tmp_path / "data"
    write_synthetic_dataset(out, num_scenes=2, views_per_scene=2, height=24, width=32, seed=3)
    victim = tmp_path / "victim" / "scene"
    victim.parent.mkdir()
    (out / "scene_00000").rename(victim)
    (out / "train.txt").write_text("../victim/scene\n")
    args = parser().parse_args(["prepare-normals", str(out)])
    with pytest.raises(ValueError, match="train.txt:1: entry '../victim/scene' leaves"):
        args.func(args)
    assert not (tmp_path / "victim" / "new_normals").exists()
