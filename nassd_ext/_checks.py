"""Argument checks shared by the typed wrappers and the pure-torch references.

Each check raises ``ValueError`` (or ``TypeError``) with a message that names the argument and says
what was expected. The C++ kernels keep their own ``TORCH_CHECK`` guards for direct
``torch.ops.nassd.*`` calls; these checks are the user-facing ones (with argument names, and the
value checks, such as a finite pose, that the kernels do not make).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

_FLOAT = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _reads_values(x: torch.Tensor) -> bool:
    """Whether the value checks (finite pose, invertible K) read x.

    They read tensor contents, so they run on CPU tensors only: on a GPU each read would stall
    the stream (a host synchronisation per call), and under torch.compile there are no values.
    The kernels stay safe without them: a non-finite projection samples zeros.
    """
    compiler = getattr(torch, "compiler", None)
    return x.device.type == "cpu" and not (compiler is not None and compiler.is_compiling())


def tensor(name: str, x, dims: Sequence[int], what: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {what}, got {type(x).__name__}")
    if x.dim() not in dims:
        raise ValueError(f"{name} must be {what}, got shape {tuple(x.shape)}")
    return x


def floating(name: str, x: torch.Tensor) -> None:
    if x.dtype not in _FLOAT:
        raise TypeError(f"{name} must be float16, bfloat16, float32 or float64, got {x.dtype}")


def same_device(ref_name: str, ref: torch.Tensor, **others: Optional[torch.Tensor]) -> None:
    # Runs before the shape checks of the others, so it is the first to meet a list or a number.
    for name, t in others.items():
        if t is not None and not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t is not None and t.device != ref.device:
            raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}")


def batch(name: str, x: torch.Tensor, b: int, what: str) -> None:
    if x.shape[0] != b:
        raise ValueError(f"{name} must have batch size {b} ({what}), got shape {tuple(x.shape)}")


def intrinsics(name: str, K: torch.Tensor, b: int) -> None:
    tensor(name, K, (3,), "(B,3,3) intrinsics")
    if tuple(K.shape[1:]) != (3, 3):
        raise ValueError(f"{name} must be (B,3,3) intrinsics, got shape {tuple(K.shape)}")
    batch(name, K, b, "one K per sample")
    floating(name, K)
    if _reads_values(K):
        if not bool(torch.isfinite(K).all()):
            raise ValueError(f"{name} has non-finite entries")
        if bool(((K[:, 0, 0] == 0) | (K[:, 1, 1] == 0)).any()):
            raise ValueError(f"{name} is not invertible: a focal length fx or fy is 0")


def pose(name: str, T: torch.Tensor, b: int) -> None:
    tensor(name, T, (3,), "(B,4,4) or (B,3,4) pose")
    if T.shape[1] not in (3, 4) or T.shape[2] != 4:
        raise ValueError(f"{name} must be (B,4,4) or (B,3,4), got shape {tuple(T.shape)}")
    batch(name, T, b, "one pose per sample")
    floating(name, T)
    if not _reads_values(T):
        return
    if not bool(torch.isfinite(T).all()):
        raise ValueError(f"{name} has non-finite entries (NaN or inf pose)")
    # X_src = R X_ref + t with R a rotation: an all-zero or scaled R would project every
    # point to one pixel, or to the wrong ones, without error.
    R = T[:, :3, :3].double()
    error = (R.transpose(1, 2) @ R - torch.eye(3, dtype=R.dtype)).abs().amax((1, 2))
    tolerance = max(1e-3, 8 * torch.finfo(T.dtype).eps)
    bad = (error > tolerance) | (torch.linalg.det(R) <= 0)
    if bool(bad.any()):
        i = int(bad.nonzero()[0])
        raise ValueError(f"{name}[{i}] is not a rigid motion: its 3x3 R must be a rotation "
                         f"(R^T R = I, det R = +1), got max |R^T R - I| = {float(error[i]):.3g}, "
                         f"det R = {float(torch.linalg.det(R[i])):.3g}")


def choice(name: str, value: str, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def plane_sweep_volume(ref, src, K_ref, K_src, src_T_ref, depths, mode, groups) -> None:
    tensor("ref", ref, (4,), "(B,C,H,W) reference features")
    tensor("src", src, (4,), "(B,C,Hs,Ws) source features")
    floating("ref", ref)
    if src.dtype != ref.dtype:
        raise TypeError(f"src has dtype {src.dtype} but ref has {ref.dtype}; they must match")
    B, C, H, W = ref.shape
    if src.shape[:2] != ref.shape[:2]:
        raise ValueError(f"src must be (B,C,Hs,Ws) with B,C of ref {tuple(ref.shape[:2])}, "
                         f"got shape {tuple(src.shape)}")
    same_device("ref", ref, src=src, K_ref=K_ref, K_src=K_src, src_T_ref=src_T_ref, depths=depths)
    intrinsics("K_ref", K_ref, B)
    intrinsics("K_src", K_src, B)
    pose("src_T_ref", src_T_ref, B)
    tensor("depths", depths, (2, 4), "(B,D) plane depths or (B,D,H,W) per-pixel depths")
    floating("depths", depths)
    batch("depths", depths, B, "one set of hypotheses per sample")
    if depths.dim() == 4 and tuple(depths.shape[2:]) != (H, W):
        raise ValueError(f"per-pixel depths must be (B,D,H,W) with H,W of ref ({H},{W}), "
                         f"got shape {tuple(depths.shape)}")
    choice("mode", mode, ("concat", "warp", "correlation"))
    if mode == "correlation" and (not isinstance(groups, int) or groups < 1 or C % groups):
        raise ValueError(f"groups must be a positive divisor of the channels C={C}, got {groups}")


def normalized_slice_sum(x, eps=1e-12) -> None:
    tensor("x", x, (5,), "(B,S,C,H,W) slices")
    floating("x", x)
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps}")


def slice_net(volume, weights, dilations, shared, reduce) -> None:
    tensor("volume", volume, (5,), "(B,C,S,H,W) volume")
    floating("volume", volume)
    choice("reduce", reduce, ("sum", "normalized_sum", "none"))
    for name, values in (("weights", weights), ("dilations", dilations)):
        # A tensor has a length too: its first dimension, which would be miscounted as layers.
        if isinstance(values, torch.Tensor) or not hasattr(values, "__len__"):
            raise TypeError(f"{name} must be a list or tuple (one entry per layer), got "
                            f"{type(values).__name__}")
    if len(weights) == 0 or len(weights) != len(dilations):
        raise ValueError(f"weights and dilations must be non-empty and of equal length, got "
                         f"{len(weights)} weights and {len(dilations)} dilations")
    cin = volume.shape[1]
    if shared is not None:
        tensor("shared", shared, (4,), "(B,Cs,H,W) per-pixel features")
        if shared.shape[0] != volume.shape[0] or shared.shape[2:] != volume.shape[3:]:
            raise ValueError(f"shared must be (B,Cs,H,W) with B,H,W of volume "
                             f"{tuple(volume.shape)}, got shape {tuple(shared.shape)}")
        if shared.dtype != volume.dtype:
            raise TypeError(f"shared has dtype {shared.dtype} but volume has {volume.dtype}")
        same_device("volume", volume, shared=shared)
        cin += shared.shape[1]
    for i, (w, d) in enumerate(zip(weights, dilations)):
        tensor(f"weights[{i}]", w, (4,), "(Cout,Cin,3,3) conv weight")
        if w.shape[1] != cin or tuple(w.shape[2:]) != (3, 3):
            raise ValueError(f"weights[{i}] must be (Cout,{cin},3,3), got shape {tuple(w.shape)}")
        if w.dtype != volume.dtype:
            raise TypeError(f"weights[{i}] has dtype {w.dtype} but volume has {volume.dtype}")
        same_device("volume", volume, **{f"weights[{i}]": w})
        if int(d) < 1:
            raise ValueError(f"dilations[{i}] must be >= 1, got {d}")
        cin = w.shape[0]


def depth_normal_consistency(depth, normal, K, mask, reduction, beta=1.0, scale=1.0, eps=0.0) -> None:
    tensor("depth", depth, (4,), "(B,1,H,W) depth")
    if depth.shape[1] != 1:
        raise ValueError(f"depth must be (B,1,H,W), got shape {tuple(depth.shape)}")
    floating("depth", depth)
    B, _, H, W = depth.shape
    tensor("normal", normal, (4,), "(B,3,H,W) normals")
    if tuple(normal.shape) != (B, 3, H, W):
        raise ValueError(f"normal must be (B,3,H,W) = {(B, 3, H, W)}, got shape {tuple(normal.shape)}")
    if normal.dtype != depth.dtype:
        raise TypeError(f"normal has dtype {normal.dtype} but depth has {depth.dtype}")
    same_device("depth", depth, normal=normal, K=K, mask=mask)
    intrinsics("K", K, B)
    if mask is not None:
        tensor("mask", mask, (4,), "(B,1,H,W) mask")
        if tuple(mask.shape) != (B, 1, H, W):
            raise ValueError(f"mask must be (B,1,H,W) = {(B, 1, H, W)}, got shape {tuple(mask.shape)}")
    choice("reduction", reduction, ("mean", "sum", "none"))
    if not (math.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta must be finite and >= 0, got {beta}")
    if not math.isfinite(scale):
        raise ValueError(f"scale must be finite, got {scale}")
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps}")


def soft_argmin_depth(cost, depths, factor) -> None:
    tensor("cost", cost, (5,), "(B,1,D,h,w) matching cost")
    if cost.shape[1] != 1:
        raise ValueError(f"cost must be (B,1,D,h,w), got shape {tuple(cost.shape)}")
    floating("cost", cost)
    B, _, D = cost.shape[:3]
    if D < 1:
        raise ValueError(f"cost must have at least one plane (D >= 1), got shape {tuple(cost.shape)}")
    tensor("depths", depths, (2,), "(B,D) plane depths")
    floating("depths", depths)
    if tuple(depths.shape) != (B, D):
        raise ValueError(f"depths must be (B,D) = {(B, D)} for cost of shape {tuple(cost.shape)}, "
                         f"got shape {tuple(depths.shape)}")
    same_device("cost", cost, depths=depths)
    # 1/z of a plane at depth 0 is infinite and a negative one pulls E[1/z] below the floor:
    # both would give a finite but meaningless depth.
    if _reads_values(depths) and not bool((depths > 0).all()):
        value = float(depths[~(depths > 0)][0])
        raise ValueError(f"depths must be positive plane depths in (0, inf] (inf: the plane at "
                         f"infinity), got {value:g}")
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
        raise ValueError(f"factor must be a positive integer, got {factor!r}")
