"""Test helpers for the model and loss tests: a tiny MVDNet and an analytic two-view scene."""
from __future__ import annotations

import torch

from nassd.models import MVDNet

# Widths small enough for CPU tests; the architecture (layer counts, dilations, strides) is the
# full one.
TINY = dict(feature_channels=8, feature_base=4, feature_blocks=(1, 1, 1, 1), volume_channels=8,
            context_widths=(8,) * 6, nnet_channels=8, nnet_widths=(8,) * 6)


def tiny_mvdnet(num_planes: int = 16, mindepth: float = 0.5, seed: int = 0, **kwargs) -> MVDNet:
    torch.manual_seed(seed)
    return MVDNet(num_planes=num_planes, mindepth=mindepth, **{**TINY, **kwargs})


def randomise_batch_norms(module: torch.nn.Module, momentum=0.1) -> torch.nn.Module:
    """Every BatchNorm3d of module with random affine parameters and running statistics (so
    that train and eval mode differ, and no parameter is the identity)."""
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm3d):
            m.momentum = momentum
            torch.nn.init.uniform_(m.weight, 0.5, 1.5)
            torch.nn.init.uniform_(m.bias, -0.5, 0.5)
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return module


def assert_as_close_as(got, plain, truth, factor: float = 1.0, slack: float = 0.03) -> None:
    """got and plain: (output, gradients) of a node and of the plain layers under bf16 autocast;
    truth: the same in float64. Each of got's tensors has plain's dtype and shape, and its error
    (max abs, relative to truth's largest value) is at most ``factor`` times plain's + slack.
    At test sizes bf16 through BatchNorm is off by 0.05-0.4 for the layers replaced too, varying
    with the seed; a node that computes what they compute is within 0.01 of their error, a wrong
    gradient is off by about 1."""
    got, plain, truth = ([out, *grads] for out, grads in (got, plain, truth))
    for i, (a, b, t) in enumerate(zip(got, plain, truth)):
        if t is None:
            assert a is None and b is None, i
            continue
        assert a.dtype == b.dtype and a.shape == b.shape, (i, a.dtype, b.dtype)
        scale = t.abs().max().item() or 1.0
        error = (a.double() - t).abs().max().item() / scale
        bound = factor * (b.double() - t).abs().max().item() / scale + slack
        assert error <= bound, f"tensor {i}: error {error:.3g} > {bound:.3g}"


def intrinsics(batch: int, height: int, width: int, focal: float = None, dtype=torch.float32):
    focal = focal or 0.9 * width
    K = torch.tensor([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2],
                      [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).contiguous()


def random_inputs(batch: int, views: int, height: int, width: int, dtype=torch.float32, seed=1):
    """Random images, shared K and small random sideways motions."""
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(batch, 3, height, width, generator=g, dtype=dtype)
    src = torch.rand(batch, views, 3, height, width, generator=g, dtype=dtype)
    T = torch.eye(4, dtype=dtype).repeat(batch, views, 1, 1)
    T[:, :, :3, 3] = 0.1 * torch.randn(batch, views, 3, generator=g, dtype=dtype)
    T[:, :, 2, 3] *= 0.2
    return ref, src, intrinsics(batch, height, width, dtype=dtype), T


def _texture(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """A smooth RGB texture on the plane, a function of metric plane coordinates (X, Y)."""
    channels = []
    for c, (a, b, p) in enumerate(((7.0, 3.0, 0.3), (-4.0, 8.0, 1.1), (5.0, -6.0, 2.0))):
        channels.append(0.5 + 0.25 * torch.sin(a * X + b * Y + p)
                        + 0.2 * torch.sin(2.3 * a * Y - 1.7 * b * X + c))
    return torch.stack(channels, 0).clamp(0, 1)


def plane_scene(height: int = 32, width: int = 48, z0: float = 2.0, baseline: float = 0.12):
    """A fronto-parallel textured plane at depth ``z0`` seen by two cameras, rendered exactly.

    The source camera is the reference moved by ``baseline`` along +x (``X_src = X_ref - b``), so
    both views see the plane at the same depth and the images follow from the texture in closed
    form. Returns a batch of one: (ref_image, src_images, K, src_T_ref, depth_gt, normal_gt).
    """
    K = intrinsics(1, height, width)
    fx, fy, cx, cy = float(K[0, 0, 0]), float(K[0, 1, 1]), float(K[0, 0, 2]), float(K[0, 1, 2])
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                          torch.arange(width, dtype=torch.float32), indexing="ij")
    X, Y = (u - cx) / fx * z0, (v - cy) / fy * z0
    ref = _texture(X, Y)
    src = _texture(X + baseline, Y)  # the source pixel's point, in reference coordinates
    T = torch.eye(4)
    T[0, 3] = -baseline
    depth = torch.full((1, 1, height, width), z0)
    normal = torch.zeros(1, 3, height, width)
    normal[:, 2] = -1.0  # facing the camera: n . X < 0
    return ref[None], src[None, None], K, T[None, None], depth, normal


def single_thread():
    """Run a module's tests on one intra-op thread, restoring the setting afterwards.

    The networks here are tiny: their convolutions cost less than the synchronisation of a
    thread team, and on a shared 2-core machine two threads are several times slower.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
