"""--planes: a trained model swept with another number of depth planes, its weights unchanged
(nassd.training.checkpoint.model_from_checkpoint's ``num_planes``)."""
import json
import sys
from pathlib import Path

import pytest
import torch

from cli_helpers import SIZE, run_cli, train_tiny_model
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import with_planes  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model after one step of ``nassd train``: (data dir, checkpoint)."""
    return train_tiny_model(tmp_path_factory.mktemp("planes"), steps=1)


def test_the_same_weights_sweep_the_planes_asked_for(trained):
    ckpt = load_checkpoint(trained[1])
    base, base_config = model_from_checkpoint(ckpt, ops="reference")
    planes = base_config.model.num_planes + 5  # odd on purpose: no multiple of the default
    more, config = model_from_checkpoint(ckpt, ops="reference", num_planes=planes)
    assert config.model.num_planes == planes
    assert ckpt["config"]["model"]["num_planes"] == base_config.model.num_planes  # not edited
    assert more.state_dict().keys() == base.state_dict().keys()
    assert all(torch.equal(value, base.state_dict()[key])
               for key, value in more.state_dict().items())

    generator = torch.Generator().manual_seed(int(torch.randint(0, 2 ** 31, ())))
    height, width = SIZE
    K = torch.tensor([[[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]]])
    src_T_ref = torch.eye(4)[None, None].clone()
    src_T_ref[..., 0, 3] = 0.3
    with torch.no_grad():
        out = more.mvdnet(torch.rand(1, 3, height, width, generator=generator),
                          torch.rand(1, 1, 3, height, width, generator=generator), K, src_T_ref,
                          return_probability=True)
    assert out.probability.shape == (1, planes, height, width)
    mindepth = config.model.mindepth
    # soft-argmin over planes k at mindepth * D / k: no nearer than the nearest plane, and finite
    # (the expected inverse depth is clamped at 1% of the farthest finite plane's, nassd_ext.ops)
    assert out.depth.min() >= mindepth * planes / (planes - 1) * (1 - 1e-5)
    assert out.depth.max() <= 100 * mindepth * planes * (1 + 1e-5)


def test_evaluate_scores_up_to_the_farther_sweep(trained, tmp_path):
    data_dir, checkpoint = trained
    planes = 23
    assert run_cli("evaluate", "--checkpoint", checkpoint, "--data", f"synthetic={data_dir}",
                   "--ops", "reference", "--out-dir", tmp_path, "--no-progress",
                   "--size", "32x48", "--planes", planes) == 0
    report = json.loads((tmp_path / "metrics.json").read_text())
    mindepth = load_checkpoint(checkpoint)["config"]["model"]["mindepth"]
    assert report["num_planes"] == planes
    assert report["depth_range"] == pytest.approx([mindepth, mindepth * planes])


def test_a_file_at_other_planes_is_what_the_option_gives(trained, tmp_path):
    # bench/with_planes.py: the config edited, the checksum redone (load_checkpoint verifies it)
    source = trained[1]
    with_planes.main([str(source), str(tmp_path / "p11.pt"), "11"])
    copy = load_checkpoint(tmp_path / "p11.pt")
    assert copy["config"]["model"]["num_planes"] == 11
    original = load_checkpoint(source)
    assert {k: v for k, v in copy["config"].items() if k != "model"} == \
        {k: v for k, v in original["config"].items() if k != "model"}
    model, config = model_from_checkpoint(copy)
    option, option_config = model_from_checkpoint(original, num_planes=11)
    assert config == option_config
    assert all(torch.equal(v, option.state_dict()[k]) for k, v in model.state_dict().items())


@pytest.mark.parametrize("value", ["1", "0", "-4", "2.5", "many"])
def test_a_bad_plane_count_names_the_option(value, capsys):
    with pytest.raises(SystemExit) as raised:
        run_cli("infer", "--planes", value)
    assert raised.value.code == 2
    err = capsys.readouterr().err
    assert "--planes" in err and "depth planes >= 2" in err and repr(value) in err
