"""The model that ships with nassd, for the commands that run a model without ``--checkpoint``.

One file, ``nassd_synthetic_bf16.pt`` (weights, config and the commit that trained it): a wheel
carries it as ``nassd/weights/`` (CMakeLists.txt installs it there from ``models/``); a source
tree (``PYTHONPATH=.:python``, or an editable install) has it in ``models/``.
"""
from pathlib import Path
from typing import Optional

SHIPPED_MODEL_NAME = "nassd_synthetic_bf16.pt"
# The image size the shipped model was trained at (bench/train_cpu_model.sh: crops of 240x320
# scenes that keep their focal length; then bench/gpu_model.sh: whole 240x320 views): the
# commands run it at about this size by default.
SHIPPED_MODEL_SIZE = (240, 320)
_PACKAGE = Path(__file__).resolve().parents[1]  # nassd/
# The two DeMoN samples of a source tree (data/demon_samples): viz and evaluate's data when
# they run the shipped model (its training data is not on a user's machine).
SAMPLE_SCENES = _PACKAGE.parents[1] / "data" / "demon_samples"
SHIPPED_MODEL_PLACES = (_PACKAGE / "weights" / SHIPPED_MODEL_NAME,
                        _PACKAGE.parents[1] / "models" / SHIPPED_MODEL_NAME)


def shipped_model() -> Optional[Path]:
    """The shipped model file, or None where this installation has none."""
    return next((path for path in SHIPPED_MODEL_PLACES if path.is_file()), None)


def checkpoint_or_shipped(checkpoint: Optional[Path], command: str) -> Path:
    """``checkpoint`` if given, else the shipped model (saying so), else a clear error."""
    if checkpoint is not None:
        return checkpoint
    shipped = shipped_model()
    if shipped is None:
        places = " or ".join(str(path) for path in SHIPPED_MODEL_PLACES)
        raise ValueError(f"no model: nassd {command} needs --checkpoint PATH, a checkpoint "
                         f"written by nassd train (runs/<name>/checkpoints/best.pt), and this "
                         f"installation has no shipped model ({places})")
    print(f"no --checkpoint: using the shipped model {shipped}")
    return shipped


def sample_data(command: str) -> tuple[str, Path]:
    """``("demon", data/demon_samples)``, the data a command runs the shipped model on by
    default, or a clear error where this installation has no samples (not a source tree)."""
    if not SAMPLE_SCENES.is_dir():
        raise ValueError(f"nassd {command} with the shipped model needs --data NAME=PATH (no "
                         f"DeMoN samples at {SAMPLE_SCENES}: not a source tree)")
    return "demon", SAMPLE_SCENES
