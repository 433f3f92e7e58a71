"""Loads the compiled ops (nassd_ext._C), which registers torch.ops.nassd.*."""
from __future__ import annotations

from typing import Optional

import torch  # noqa: F401  (libtorch must be loaded before the extension)

_C = None
load_error: Optional[BaseException] = None
try:
    from . import _C  # type: ignore[no-redef]
except ImportError as exc:  # the package stays usable through nassd_ext.reference
    load_error = exc


def available() -> bool:
    """True when the compiled ops were built and load."""
    return _C is not None


def require() -> None:
    if _C is None:
        raise RuntimeError(
            "nassd_ext._C is not built or failed to load "
            f"({load_error}); build it with `pip install --no-build-isolation .` against the "
            "installed torch, or use the pure-torch ops in nassd_ext.reference (--ops reference)")


def build_info() -> dict:
    """How the extension was built: version, with_cuda, cuda_version, torch_version, ...

    Adds ``torch_runtime_version`` (the torch running now) and ``loaded``.
    """
    if _C is None:
        return {"loaded": False, "with_cuda": False, "error": str(load_error),
                "torch_runtime_version": torch.__version__}
    info = dict(_C.build_info())
    info["loaded"] = True
    info["torch_runtime_version"] = torch.__version__
    return info
