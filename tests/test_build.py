"""The extension was built against the torch that runs it, with CUDA exactly when torch has it."""
import torch

import nassd_ext


def test_build_info_matches_the_running_torch():
    info = nassd_ext.build_info()
    assert info["loaded"], info.get("error")
    assert info["torch_version"] == torch.__version__  # an isolated build would differ
    if torch.version.cuda is None:
        assert info["with_cuda"] is False and info["cuda_version"] is None
    assert {"version", "with_openmp", "torch_runtime_version"} <= set(info)


def test_every_op_is_registered_for_cpu():
    ops = ["plane_sweep_volume", "_plane_sweep_volume_backward", "normalized_slice_sum",
           "_normalized_slice_sum_backward", "depth_normal_consistency",
           "_depth_normal_consistency_backward", "slice_net", "_slice_net_backward"]
    for name in ops:
        op = getattr(torch.ops.nassd, name).default
        assert torch._C._dispatch_has_kernel_for_dispatch_key(op.name(), "CPU") or \
            torch._C._dispatch_has_kernel_for_dispatch_key(op.name(), "CompositeExplicitAutograd"), name
