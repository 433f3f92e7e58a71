"""The repository's two DeMoN samples (data/demon_samples, DPSNet's MIT licence beside them),
or the folder NASSD_SAMPLE_DATA names. They ship with the repository, so their absence is an
error of the checkout, not a reason to skip."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEMON_SAMPLES = Path(os.environ.get("NASSD_SAMPLE_DATA") or REPO / "data" / "demon_samples")
MVS_SCENE = DEMON_SAMPLES / "mvs_test_00000"
SUN3D_SCENE = DEMON_SAMPLES / "sun3d_train_0.1m_to_0.2m_00000"


def demon_scenes() -> list[Path]:
    """The sample scene folders (with cam.txt); an error naming the folder if there are none."""
    scenes = sorted(p for p in DEMON_SAMPLES.glob("*") if (p / "cam.txt").is_file())
    if not scenes:
        raise FileNotFoundError(f"no DeMoN scene folders (with cam.txt) in {DEMON_SAMPLES}: "
                                "data/demon_samples is part of the repository "
                                "(or set NASSD_SAMPLE_DATA)")
    return scenes
