"""Smoke tests of the command line, in-process: every subcommand on tiny synthetic data."""
import json

import numpy as np
import pytest

from cli_helpers import (SIZE, depth_in_millimetres, run_cli, train_tiny_model,
                         write_tiny_config)
from nassd.data import read_scene
from nassd.data.geometry import relative_pose


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained for two steps through ``nassd train``: (data dir, checkpoint)."""
    root = tmp_path_factory.mktemp("cli")
    data_dir, checkpoint = train_tiny_model(root, steps=2)
    run = root / "run"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["best.pt",
                                                                        "step_00000002.pt"]
    assert (run / "config.yaml").is_file() and (run / "train_log.csv").is_file()
    return data_dir, checkpoint


def test_synth_writes_a_dataset(tmp_path):
    assert run_cli("synth", tmp_path / "s", "--scenes", 2, "--height", 32, "--width", 48) == 0
    assert (tmp_path / "s" / "train.txt").is_file()


def test_evaluate_writes_table_json_and_csv(trained, tmp_path, capsys):
    data_dir, checkpoint = trained
    assert run_cli("evaluate", "--checkpoint", checkpoint, "--data", f"synthetic={data_dir}",
                   "--ops", "reference", "--out-dir", tmp_path, "--no-progress",
                   "--size", "32x48", "--batch-size", 2, "--pictures", 1) == 0
    out = capsys.readouterr().out
    assert [p.name for p in (tmp_path / "pictures").iterdir()] == ["synthetic_000.png"]
    assert "abs_rel" in out and "n_mean" in out
    results = json.loads((tmp_path / "metrics.json").read_text())["results"]["synthetic"]
    assert {"all", "planar", "textureless"} <= set(results)
    for key in ("abs_rel", "abs_diff", "abs_inv", "sq_rel", "rmse", "rmse_log", "delta_1_25",
                "normal_mean", "normal_median", "normal_pct_11_25"):
        assert np.isfinite(results["all"][key]), key
    header = (tmp_path / "per_image.csv").read_text().splitlines()[0]
    assert header.startswith("dataset,image,region,abs_rel")


def test_infer_from_scene_and_from_files(trained, tmp_path, capsys):
    data_dir, checkpoint = trained
    scene_dir = data_dir / "scene_00002"
    assert run_cli("infer", "--checkpoint", checkpoint, "--scene", scene_dir, "--ref-frame", 1,
                   "--ops", "reference", "--out-dir", tmp_path / "a") == 0
    depth = np.load(tmp_path / "a" / "depth.npy")
    assert depth.shape == SIZE and np.isfinite(depth).all()
    confidence = np.load(tmp_path / "a" / "confidence.npy")
    assert ((confidence > 0) & (confidence <= 1)).all()
    for name in ("depth.png", "normal.png", "confidence.png", "normal.npy"):
        assert (tmp_path / "a" / name).is_file(), name
    ply = (tmp_path / "a" / "points.ply").read_bytes()
    count = int(ply.split(b"element vertex ")[1].split(b"\n")[0])
    assert count > 0 and len(ply.split(b"end_header\n", 1)[1]) == 15 * count

    # The same views as files: K and src_T_ref text matrices.
    scene = read_scene(scene_dir)
    np.savetxt(tmp_path / "K.txt", scene.K)
    poses = []
    for j in (0, 2):
        poses.append(tmp_path / f"pose{j}.txt")
        np.savetxt(poses[-1], relative_pose(scene.poses[j], scene.poses[1]))
    assert run_cli("infer", "--checkpoint", checkpoint, "--ref", scene.images[1],
                   "--src", scene.images[0], scene.images[2], "--K", tmp_path / "K.txt",
                   "--poses", *poses, "--ops", "reference", "--out-dir", tmp_path / "b",
                   "--figure-format", "svg") == 0
    np.testing.assert_allclose(np.load(tmp_path / "b" / "depth.npy"), depth, rtol=1e-4)
    for name in ("depth.svg", "normal.svg", "confidence.svg"):
        assert (tmp_path / "b" / name).read_bytes().startswith(b"<?xml"), name

    # --fast on the CPU: channels-last weights, the same depth to float32 reassociation.
    assert run_cli("infer", "--checkpoint", checkpoint, "--scene", scene_dir, "--ref-frame", 1,
                   "--ops", "reference", "--fast", "--out-dir", tmp_path / "c") == 0
    assert "time per stage" in capsys.readouterr().out
    np.testing.assert_allclose(np.load(tmp_path / "c" / "depth.npy"), depth, rtol=1e-3)


def test_without_checkpoint_or_shipped_model_the_commands_fail_clearly(tmp_path, monkeypatch,
                                                                        capsys):
    # An installation without the shipped model (tests/test_pretrained.py runs the one with it).
    monkeypatch.setattr("nassd.training.shipped.SHIPPED_MODEL_PLACES", (tmp_path / "none.pt",))
    for command in (("infer", "--scene", tmp_path), ("evaluate",), ("demo", "--pretrained")):
        assert run_cli(*command) == 1
        err = capsys.readouterr().err
        assert "needs --checkpoint" in err and "no shipped model" in err, (command, err)


def test_infer_missing_pose_file(trained, tmp_path, capsys):
    data_dir, checkpoint = trained
    scene = read_scene(data_dir / "scene_00000")
    np.savetxt(tmp_path / "K.txt", scene.K)
    assert run_cli("infer", "--checkpoint", checkpoint, "--ref", scene.images[0],
                   "--src", scene.images[1], "--K", tmp_path / "K.txt",
                   "--poses", tmp_path / "nope.txt", "--ops", "reference") == 1
    assert "nope.txt" in capsys.readouterr().err


def test_viz_draws_the_diagnostics(trained, tmp_path, monkeypatch):
    import nassd.pictures.inside as inside

    data_dir, checkpoint = trained
    titles, save = {}, inside.save_figure
    monkeypatch.setattr(inside, "save_figure", lambda fig, path, fmt: (
        titles.setdefault(path.name, fig.get_suptitle()), save(fig, path, fmt))[1])
    assert run_cli("viz", "--checkpoint", checkpoint, "--data", f"synthetic={data_dir}",
                   "--pixel", "10,10", "--ops", "reference", "--out-dir", tmp_path) == 0
    for name in ("overview.png", "probability_offsets.png", "probability_row.png",
                 "distributions.png", "nnet_slices.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    # every figure says which model and which sample it shows
    scene = (data_dir / "test.txt").read_text().split()[0]
    assert titles == dict.fromkeys(
        ("overview", "probability_offsets", "probability_row", "distributions", "nnet_slices"),
        f"model step_00000002.pt (step 2) | sample {scene}, frame 0000")


def test_demo_with_a_tiny_budget(tmp_path, capsys):
    # An earlier demo's run is kept: this one trains into run_2.
    earlier = tmp_path / "run" / "checkpoints" / "step_00000007.pt"
    earlier.parent.mkdir(parents=True)
    earlier.write_bytes(b"an earlier run")
    # A budget that never binds: the 2 steps are the limit, however busy the machine.
    assert run_cli("demo", "--out-dir", tmp_path, "--steps", 2, "--scenes", 4, "--size",
                   "32x48", "--ops", "reference", "--no-progress", "--pictures", 1,
                   "--budget-seconds", 3600) == 0
    out = capsys.readouterr().out
    assert "synthetic untrained" in out and "synthetic trained" in out
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert report["steps"] == 2
    assert earlier.read_bytes() == b"an earlier run"
    assert report["checkpoint"].startswith(str(tmp_path / "run_2" / "checkpoints"))
    assert f"this one trains into {tmp_path / 'run_2'}" in out
    assert "fitted in the budget" not in out   # --steps stopped it, not the budget
    assert {"synthetic/untrained", "synthetic/trained"} <= set(report["results"])
    assert (tmp_path / "pictures" / "synthetic_000.png").is_file()
    assert (tmp_path / "viz" / "overview.png").is_file()
    assert f"Summary figure (input, ground truth, untrained and trained prediction, metrics): " \
           f"{tmp_path / 'summary.png'}" in out
    assert (tmp_path / "summary.png").stat().st_size > 0


def test_a_demo_cut_short_by_its_budget_says_what_budget_would_do():
    from nassd.training.demo import ENOUGH_STEPS, busy_hint

    # 37 steps in 74 s of training, 121 s in all: 2 s a step, so ENOUGH_STEPS need about
    # 121 + (ENOUGH_STEPS - 37) * 2 s, rounded up to 10 s.
    hint = busy_hint(37, 74.0, 121.0)
    needed = 121 + (ENOUGH_STEPS - 37) * 2
    assert hint.startswith("only 37 steps (2.0 s a step) fitted in the budget (load average ")
    assert hint.endswith(f"--budget-seconds {-(-needed // 10) * 10}")
    assert busy_hint(ENOUGH_STEPS, 100.0, 180.0) is None and busy_hint(0, 0.0, 60.0) is None


def test_bench_runs_the_scripts_or_says_where_they_are(tmp_path, monkeypatch, capfd):
    import nassd.commands.bench as bench_command

    monkeypatch.setattr(bench_command, "bench_dir", lambda: tmp_path)
    assert run_cli("bench", "ops") == 1
    assert "bench_ops.py" in capfd.readouterr().err
    (tmp_path / "bench_ops.py").write_text("import sys; print('ran', sys.argv[1:])")
    assert run_cli("bench", "ops", "--iters", "3") == 0
    assert "ran ['--iters', '3']" in capfd.readouterr().out



def test_synth_onto_an_existing_file_names_it(tmp_path, capsys):
    (tmp_path / "taken").write_text("")
    assert run_cli("synth", tmp_path / "taken", "--scenes", 1, "--height", 32,
                   "--width", 48) == 1
    assert "taken is a file, not a folder" in capsys.readouterr().err


def test_evaluate_with_no_scorable_image_is_an_error(trained, tmp_path, capsys):
    data_dir, checkpoint = trained
    mm = depth_in_millimetres(data_dir, tmp_path / "mm")
    assert run_cli("evaluate", "--checkpoint", checkpoint, "--data", f"synthetic={mm}",
                   "--ops", "reference", "--out-dir", tmp_path / "out", "--no-progress") == 1
    assert "no image has ground truth to score" in capsys.readouterr().err
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_infer_rejects_a_source_image_of_another_size(trained, tmp_path, capsys):
    from PIL import Image

    data_dir, checkpoint = trained
    scene = read_scene(data_dir / "scene_00000")
    np.savetxt(tmp_path / "K.txt", scene.K)
    np.savetxt(tmp_path / "pose.txt", relative_pose(scene.poses[1], scene.poses[0]))
    big = tmp_path / "big.png"
    Image.open(scene.images[1]).resize((2 * SIZE[1], 2 * SIZE[0])).save(big)
    assert run_cli("infer", "--checkpoint", checkpoint, "--ref", scene.images[0],
                   "--src", big, "--K", tmp_path / "K.txt", "--poses", tmp_path / "pose.txt",
                   "--ops", "reference", "--out-dir", tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert f"big.png is {2 * SIZE[0]}x{2 * SIZE[1]} but the reference" in err
    assert not (tmp_path / "out" / "depth.npy").exists()


def test_infer_refuses_a_checkpoint_with_nan_weights(trained, tmp_path, capsys):
    import torch

    from nassd.training.checkpoint import CheckpointManager, load_checkpoint

    data_dir, checkpoint = trained
    state = load_checkpoint(checkpoint)
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][name] = torch.full_like(state["model"][name], float("nan"))
    bad = CheckpointManager(tmp_path).save(
        {k: v for k, v in state.items() if k not in ("format", "version", "step", "checksum")}, 1)
    assert run_cli("infer", "--checkpoint", bad, "--scene", data_dir / "scene_00000",
                   "--ops", "reference", "--out-dir", tmp_path / "out") == 1
    assert f"holds non-finite weights ({name})" in capsys.readouterr().err
    assert not (tmp_path / "out" / "depth.npy").exists()


def _files_of_scene(data_dir, tmp_path):
    """Scene 0's frames 0 (reference) and 1 as infer's file inputs: (ref, src, K file, pose)."""
    scene = read_scene(data_dir / "scene_00000")
    np.savetxt(tmp_path / "K.txt", scene.K)
    pose = relative_pose(scene.poses[1], scene.poses[0])
    return scene, pose


@pytest.mark.parametrize("bad", ["zero pose", "scaled R", "negative fx", "last row"])
def test_infer_refuses_cameras_that_are_not_pinhole_and_rigid(trained, tmp_path, capsys, bad):
    data_dir, checkpoint = trained
    scene, pose = _files_of_scene(data_dir, tmp_path)
    K = scene.K.copy()
    if bad == "zero pose":
        pose = np.zeros((4, 4))
    elif bad == "scaled R":
        pose[:3, :3] *= 1000
    elif bad == "negative fx":
        K[0, 0] *= -1
    else:
        pose[3, 3] = 2
    np.savetxt(tmp_path / "pose.txt", pose)
    np.savetxt(tmp_path / "K.txt", K)
    assert run_cli("infer", "--checkpoint", checkpoint, "--ref", scene.images[0],
                   "--src", scene.images[1], "--K", tmp_path / "K.txt", "--poses",
                   tmp_path / "pose.txt", "--ops", "reference", "--out-dir", tmp_path / "out") == 1
    err = capsys.readouterr().err
    named = "K.txt: focal lengths must be positive" if bad == "negative fx" else "pose.txt: "
    assert named in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out" / "depth.npy").exists()


def test_a_singular_pose_in_a_scene_names_the_file_and_frame(trained, tmp_path, capsys):
    import shutil

    data_dir, checkpoint = trained
    scene = tmp_path / "scene"
    shutil.copytree(data_dir / "scene_00000", scene)
    poses = np.loadtxt(scene / "poses.txt")
    poses[1] = 0
    np.savetxt(scene / "poses.txt", poses)
    assert run_cli("infer", "--checkpoint", checkpoint, "--scene", scene, "--ops", "reference",
                   "--out-dir", tmp_path / "out") == 1
    assert "poses.txt: frame 0001: not a rigid pose" in capsys.readouterr().err


def _evaluate(checkpoint, data_dir, out_dir, *more):
    return run_cli("evaluate", "--checkpoint", checkpoint, "--data", f"synthetic={data_dir}",
                   "--ops", "reference", "--out-dir", out_dir, "--no-progress", *more)


def _infer(checkpoint, data_dir, out_dir, *more):
    return run_cli("infer", "--checkpoint", checkpoint, "--scene", data_dir / "scene_00000",
                   "--ops", "reference", "--out-dir", out_dir, *more)


@pytest.mark.parametrize("command", [_infer, _evaluate], ids=["infer", "evaluate"])
def test_an_out_dir_that_takes_no_files_is_one_line(trained, tmp_path, capsys, command):
    data_dir, checkpoint = trained
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert command(checkpoint, data_dir, a_file) == 1
    assert f"--out-dir {a_file} is a file, not a folder" in capsys.readouterr().err
    assert command(checkpoint, data_dir, a_file / "sub") == 1
    assert f"--out-dir {a_file / 'sub'}: cannot write there" in capsys.readouterr().err


@pytest.mark.parametrize("command", [_infer, _evaluate], ids=["infer", "evaluate"])
def test_a_read_only_out_dir_is_one_line(trained, tmp_path, capsys, command):
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    data_dir, checkpoint = trained
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    assert command(checkpoint, data_dir, locked) == 1
    assert f"--out-dir {locked}: cannot write there (Permission denied)" in \
        capsys.readouterr().err


def test_an_image_too_large_for_pil_is_one_line(trained, tmp_path, capsys, monkeypatch):
    from PIL import Image

    data_dir, checkpoint = trained
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", SIZE[0] * SIZE[1] // 4)
    assert _infer(checkpoint, data_dir, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "0000.png: too many pixels to read" in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("command", [_infer, _evaluate], ids=["infer", "evaluate"])
def test_out_of_memory_suggests_a_smaller_size(trained, tmp_path, capsys, monkeypatch, command):
    data_dir, checkpoint = trained

    def out_of_memory(*args, **kwargs):
        # What the CPU allocator raises (a RuntimeError) for an image too large for the memory.
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: "
                           "can't allocate memory: you tried to allocate 40000000000000 bytes. "
                           "Error code 12 (Cannot allocate memory)")

    module = {"infer": "nassd.commands.infer", "evaluate": "nassd.evaluation.evaluator"}
    monkeypatch.setattr(f"{module[command.__name__[1:]]}.run_model", out_of_memory)
    assert command(checkpoint, data_dir, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "out of memory running the model on" in err and "give a smaller --size HxW" in err
    assert len(err.splitlines()) == 1, err


def test_evaluate_batch_size_below_one_is_refused(trained, tmp_path, capsys):
    data_dir, checkpoint = trained
    for size in (0, -2):
        assert _evaluate(checkpoint, data_dir, tmp_path / "out", "--batch-size", size) == 1
        assert f"--batch-size must be >= 1 (images per forward pass), got {size}" in \
            capsys.readouterr().err


def test_a_data_loader_worker_error_is_one_line(trained, tmp_path, capsys):
    import shutil

    data_dir, _ = trained
    broken = tmp_path / "data"
    shutil.copytree(data_dir, broken)
    for depth in broken.glob("scene_*/[0-9][0-9][0-9][0-9].npy"):
        depth.write_bytes(b"not an array")
    config = write_tiny_config(tmp_path / "tiny.yaml", broken, tmp_path / "run")
    assert run_cli("train", "--config", config, "--steps", 1, "--workers", 1,
                   "--no-progress") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("nassd train: error: ") and "cannot read .npy array" in err[0]
    assert err[0].endswith("(in DataLoader worker process 0)")


def test_a_bad_size_names_the_argument_and_the_form_expected(capsys):
    with pytest.raises(SystemExit):
        run_cli("infer", "--size", "96by128")
    err = capsys.readouterr().err
    assert "argument --size: expected a size HxW such as 96x128, got '96by128'" in err
    assert "invalid parse_size value" not in err


def test_help_shows_defaults_and_the_amp_line(capsys):
    with pytest.raises(SystemExit):
        run_cli("evaluate", "--help")
    text = " ".join(capsys.readouterr().out.split())
    assert "--amp {none,bf16,fp16} autocast precision" in text and "(default eval)" in text
    with pytest.raises(SystemExit):
        run_cli("train", "--help")
    text = " ".join(capsys.readouterr().out.split())
    assert "samples per process and micro-batch (default 4)" in text
    assert "--preset {cpu}" in text
