"""The ops' wrappers and references on inputs of the wrong kind (lists, numbers) and on the meta
device: a TypeError naming the argument, or — on meta — the output's shape (shape inference)."""
import pytest
import torch

import nassd_ext
from nassd_ext import reference

IMPLS = pytest.mark.parametrize("impl", [nassd_ext, reference], ids=["kernel", "reference"])


def _sweep_inputs(device="cpu"):
    K = torch.tensor([[[20.0, 0, 5], [0, 20, 4], [0, 0, 1]]])
    T = torch.eye(4)[None]
    T[0, 0, 3] = 0.1
    tensors = dict(ref=torch.rand(1, 4, 7, 9), src=torch.rand(1, 4, 6, 8), K_ref=K, K_src=K,
                   src_T_ref=T, depths=torch.tensor([[1.0, 2.0, 4.0]]))
    return {k: v.to(device) for k, v in tensors.items()}


@IMPLS
@pytest.mark.parametrize("name", ["ref", "src", "K_ref", "K_src", "src_T_ref", "depths"])
def test_plane_sweep_volume_list_input_names_the_argument(impl, name):
    inputs = _sweep_inputs()
    inputs[name] = inputs[name].tolist()
    with pytest.raises(TypeError, match=f"^{name} must be a torch.Tensor"):
        impl.plane_sweep_volume(**inputs)


@IMPLS
def test_consistency_and_slice_net_list_inputs_name_the_argument(impl):
    K = _sweep_inputs()["K_ref"]
    depth, normal = torch.rand(1, 1, 5, 6) + 1, torch.rand(1, 3, 5, 6)
    with pytest.raises(TypeError, match="^mask must be a torch.Tensor"):
        impl.depth_normal_consistency(depth, normal, K, mask=[[1.0]])
    with pytest.raises(TypeError, match="^K must be a torch.Tensor"):
        impl.depth_normal_consistency(depth, normal, K.tolist())
    volume = torch.rand(1, 2, 3, 5, 5)
    with pytest.raises(TypeError, match="^weights must be a list or tuple"):
        impl.slice_net(volume, torch.rand(2, 2, 3, 3), [1])   # one weight given bare
    with pytest.raises(TypeError, match="^dilations must be a list or tuple"):
        impl.slice_net(volume, [torch.rand(2, 2, 3, 3)], 1)


@IMPLS
def test_meta_inputs_give_the_output_shape(impl):
    volume = impl.plane_sweep_volume(**_sweep_inputs("meta"), mode="correlation", groups=2)
    assert volume.device.type == "meta" and volume.shape == (1, 2, 3, 7, 9)
    K = _sweep_inputs("meta")["K_ref"]
    loss = impl.depth_normal_consistency(torch.rand(1, 1, 5, 6, device="meta"),
                                         torch.rand(1, 3, 5, 6, device="meta"), K,
                                         reduction="none")
    assert loss.device.type == "meta" and loss.shape == (1, 2, 5, 6)
    normal = impl.normalized_slice_sum(torch.rand(1, 2, 3, 4, 5, device="meta"))
    assert normal.device.type == "meta" and normal.shape == (1, 3, 4, 5)
