"""Packed checkpoints resume a run exactly; exported models load for inference."""
import json

import pytest
import torch

from cli_helpers import run_cli, tiny_config, write_tiny_data
from nassd.training.checkpoint import (CheckpointError, load_checkpoint, model_from_checkpoint,
                                       save_atomic, save_checkpoint)
from nassd.training.compact_checkpoint import (export_model, find_parts, pack_checkpoint,
                                               unpack_checkpoint)
from nassd.training.loop import build_model, train


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_tiny_data(tmp_path_factory.mktemp("tiny_data"))


def untrained_checkpoint(data_dir, path):
    """A checkpoint of the tiny model as built, without training it."""
    config = tiny_config(data_dir, path.parent)
    state = {"step": 0, "config": config.to_dict(), "model": build_model(config).state_dict()}
    return save_checkpoint(state, path)


def test_a_run_resumed_from_packed_parts_on_a_fresh_folder_continues_exactly(data_dir, tmp_path):
    straight = train(tiny_config(data_dir, tmp_path / "straight", steps=3), progress=False)
    first = train(tiny_config(data_dir, tmp_path / "job1", steps=2), progress=False)
    parts = pack_checkpoint(first.checkpoint, tmp_path / "returned", max_part_bytes=64 * 1024)
    assert len(parts) >= 2 and all(p.stat().st_size <= 64 * 1024 for p in parts)
    assert [p.name for p in parts] == [f"checkpoint.{i}of{len(parts)}.pt"
                                       for i in range(len(parts))]
    # the next job: another folder, other RNG states, only the parts
    torch.manual_seed(99)
    resume = unpack_checkpoint(tmp_path / "returned", tmp_path / "job2" / "resume.pt")
    original, rebuilt = load_checkpoint(first.checkpoint), load_checkpoint(resume)
    for key, value in original["model"].items():
        assert torch.equal(value, rebuilt["model"][key]), key
    for a, b in zip(original["optimizer"]["state"].values(),
                    rebuilt["optimizer"]["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in a)
    second = train(tiny_config(data_dir, tmp_path / "job2" / "run", steps=3), resume=str(resume),
                   progress=False)
    assert first.losses + second.losses == straight.losses


def test_missing_foreign_and_damaged_parts_are_named(data_dir, tmp_path):
    source = untrained_checkpoint(data_dir, tmp_path / "source.pt")
    parts = pack_checkpoint(source, tmp_path / "a", max_part_bytes=64 * 1024)
    changed = load_checkpoint(source)
    changed["step"] = 7
    other = pack_checkpoint(save_checkpoint(changed, tmp_path / "other.pt"), tmp_path / "b",
                            max_part_bytes=64 * 1024)
    parts[1].unlink()
    with pytest.raises(CheckpointError, match=r"needs parts 0\.\.\d+"):
        unpack_checkpoint(tmp_path / "a", tmp_path / "x.pt")
    pack_checkpoint(source, tmp_path / "a", max_part_bytes=64 * 1024)
    assert len(find_parts(tmp_path / "a")) == len(parts)
    saved = torch.load(other[0], weights_only=True)
    saved["index"], saved["count"] = 0, len(parts)
    save_atomic(saved, parts[0])                     # a part of another packing
    with pytest.raises(CheckpointError, match="another checkpoint"):
        unpack_checkpoint(tmp_path / "a", tmp_path / "x.pt")
    pack_checkpoint(source, tmp_path / "a", max_part_bytes=64 * 1024)
    damaged = torch.load(parts[1], weights_only=True)
    damaged["data"][100] ^= 1
    save_atomic(damaged, parts[1])
    with pytest.raises(CheckpointError, match="SHA-256"):
        unpack_checkpoint(tmp_path / "a", tmp_path / "x.pt")
    with pytest.raises(FileNotFoundError, match="no packed checkpoint"):
        unpack_checkpoint(tmp_path / "empty", tmp_path / "x.pt")


def test_exported_half_precision_model_runs_and_names_a_config_mismatch(data_dir, tmp_path):
    source = untrained_checkpoint(data_dir, tmp_path / "source.pt")
    exported = export_model(source, tmp_path / "model.pt", "bf16", commit="abc123")
    ckpt = load_checkpoint(exported)
    assert ckpt["commit"] == "abc123" and ckpt["weights_dtype"] == "bf16"
    assert all(v.dtype == torch.bfloat16 for v in ckpt["model"].values() if v.is_floating_point())
    model, _ = model_from_checkpoint(ckpt)
    full, _ = model_from_checkpoint(load_checkpoint(source))
    for name, value in full.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(model.state_dict()[name], value, rtol=1e-2, atol=1e-2)
    ckpt["config"]["model"]["feature_base"] += 2
    with pytest.raises(CheckpointError, match="do not fit the model of its own config"):
        model_from_checkpoint(ckpt, path=exported)
    with pytest.raises(ValueError, match="over the 0.0 MB limit"):
        export_model(source, tmp_path / "big.pt", max_bytes=1000)
    with pytest.raises(ValueError, match="dtype"):
        export_model(source, tmp_path / "x.pt", "int8")


def test_infer_and_demo_run_an_exported_model(data_dir, tmp_path):
    exported = export_model(untrained_checkpoint(data_dir, tmp_path / "source.pt"),
                            tmp_path / "model.pt", "fp16", commit="abc123")
    assert run_cli("infer", "--checkpoint", exported, "--scene", data_dir / "scene_00002",
                   "--ops", "reference", "--device", "cpu", "--out-dir", tmp_path / "infer") == 0
    assert (tmp_path / "infer" / "depth.npy").is_file()
    earlier = tmp_path / "demo" / "run" / "checkpoints" / "best.pt"  # an earlier demo's run
    earlier.parent.mkdir(parents=True)
    earlier.write_bytes(b"kept")
    assert run_cli("demo", "--pretrained", exported, "--out-dir", tmp_path / "demo", "--scenes", 4,
                   "--size", "32x48", "--textures", "solid", "--ops", "reference",
                   "--device", "cpu", "--no-progress", "--pictures", 1) == 0
    report = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert report["pretrained"] and report["steps"] == 0
    assert earlier.read_bytes() == b"kept"
    assert {"synthetic/untrained", "synthetic/trained"} <= set(report["results"])
