"""The ops' wrappers and references on inputs of the wrong kind (lists, numbers) and on the meta
device: a TypeError naming the argument, or — on meta — the output's shape (shape inference)."""
import re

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


def _direct_calls():
    """Each op called through torch.ops.nassd with CPU tensors: (op, its tensor arguments by
    name in order, the other arguments)."""
    sweep = _sweep_inputs()
    depth, normal = torch.rand(1, 1, 5, 6) + 1, torch.rand(1, 3, 5, 6)
    volume, weight = torch.rand(1, 2, 3, 5, 5), torch.rand(2, 3, 3, 3)
    return {
        "plane_sweep_volume": (sweep, ("concat", 1)),
        "soft_argmin_depth": ({"cost": torch.rand(1, 1, 3, 2, 2),
                               "depths": torch.tensor([[1.0, 2.0, 4.0]])}, (2,)),
        "depth_normal_consistency": ({"depth": depth, "normal": normal, "K": sweep["K_ref"],
                                      "mask": torch.ones(1, 1, 5, 6, dtype=torch.bool)},
                                     (1.0, 100.0, 1e-3, "mean")),
        "slice_net": ({"volume": volume, "weights": [weight], "dilations": [1],
                       "shared": torch.rand(1, 1, 5, 5)}, (0.1, "sum", 3)),
    }


def _one_meta_cases():
    # Every tensor argument but the first, which the others are compared with.
    for op, (tensors, _) in _direct_calls().items():
        for name in list(tensors)[1:]:
            if name != "dilations":
                yield op, name


@pytest.mark.parametrize("op,name", list(_one_meta_cases()))
def test_direct_call_with_one_meta_tensor_names_it(op, name):
    # The dispatcher sends any call with a meta tensor to the fake kernel: it must refuse mixed
    # devices as the CPU and CUDA kernels do, not return uninitialised CPU memory.
    tensors, rest = _direct_calls()[op]
    value = tensors[name]
    tensors[name] = [t.to("meta") for t in value] if isinstance(value, list) else value.to("meta")
    label = re.escape("weights[0]" if name == "weights" else name)
    with pytest.raises(RuntimeError, match=f"^{op}: {label} is on meta but {next(iter(tensors))} "
                                           "is on cpu$"):
        getattr(torch.ops.nassd, op)(*tensors.values(), *rest)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("op,name", list(_one_meta_cases()))
def test_direct_call_with_one_cuda_tensor_names_it(op, name):
    # Here the CUDA kernels' own checks (csrc/ops/<op>.cpp) answer.
    tensors, rest = _direct_calls()[op]
    value = tensors[name]
    tensors[name] = [t.cuda() for t in value] if isinstance(value, list) else value.cuda()
    label = re.escape("weights[0]" if name == "weights" else name)
    with pytest.raises(RuntimeError, match=f"{op}: {label} is on cuda:0 but "
                                           f"{next(iter(tensors))} is on cpu"):
        getattr(torch.ops.nassd, op)(*tensors.values(), *rest)
