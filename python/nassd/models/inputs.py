"""Checks of a model's inputs, with errors that name the argument (DESIGN §5)."""
from __future__ import annotations

import torch

_FLOAT = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _shape(x) -> str:
    return str(tuple(x.shape)) if isinstance(x, torch.Tensor) else type(x).__name__


def check_mvs_inputs(ref_image, src_images, K, src_T_ref, multiple: int) -> None:
    """Validate ``(ref_image, src_images, K, src_T_ref)`` of a multi-view depth network.

    ref_image (B,3,H,W) with H, W divisible by ``multiple``; src_images (B,S,3,H,W), S >= 1;
    K (B,3,3) pinhole intrinsics with finite, nonzero focal lengths and last row (0,0,1);
    src_T_ref (B,S,4,4) or (B,S,3,4), finite. Raises ValueError (TypeError for a non-tensor or
    a non-floating dtype) naming the argument.
    """
    for name, x in (("ref_image", ref_image), ("src_images", src_images), ("K", K),
                    ("src_T_ref", src_T_ref)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dtype not in _FLOAT:
            raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
        if x.device != ref_image.device:
            raise ValueError(f"{name} is on {x.device} but ref_image is on {ref_image.device}")
    if ref_image.dim() != 4 or ref_image.shape[1] != 3:
        raise ValueError(f"ref_image must be (B,3,H,W), got shape {_shape(ref_image)}")
    B, _, H, W = ref_image.shape
    if H % multiple or W % multiple:
        raise ValueError(f"ref_image height and width must be multiples of {multiple} (the "
                         f"features are at 1/{multiple} resolution), got {H}x{W}")
    if (src_images.dim() != 5 or src_images.shape[0] != B
            or tuple(src_images.shape[2:]) != (3, H, W)):
        raise ValueError(f"src_images must be (B,S,3,H,W) = ({B},S,3,{H},{W}), got shape "
                         f"{_shape(src_images)}")
    S = src_images.shape[1]
    if S < 1:
        raise ValueError("src_images must hold at least one source view (S >= 1)")
    if tuple(K.shape) != (B, 3, 3):
        raise ValueError(f"K must be (B,3,3) = ({B},3,3), got shape {_shape(K)}")
    if src_T_ref.dim() != 4 or tuple(src_T_ref.shape[:2]) != (B, S) or \
            src_T_ref.shape[2] not in (3, 4) or src_T_ref.shape[3] != 4:
        raise ValueError(f"src_T_ref must be (B,S,4,4) or (B,S,3,4) with B={B}, S={S}, got "
                         f"shape {_shape(src_T_ref)}")
    if torch.compiler.is_compiling():
        return
    if not bool(torch.isfinite(K).all()):
        raise ValueError("K has non-finite entries")
    if bool(((K[:, 0, 0] == 0) | (K[:, 1, 1] == 0)).any()):
        raise ValueError("K is not invertible: a focal length fx or fy is 0")
    bottom = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not bool((K[:, 2] == bottom).all()):
        raise ValueError("K must be pinhole intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]]: its last "
                         "row is not (0, 0, 1)")
    if not bool(torch.isfinite(src_T_ref).all()):
        raise ValueError("src_T_ref has non-finite entries (NaN or inf pose)")
