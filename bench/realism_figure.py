"""The comparison picture of the realism switches (docs/synthetic_realism.png): for a few scenes
of the photo style, the first view as rendered without them, with ``lights``, and with
``lights,photometric`` (the same geometry and cameras; the JPEG at the view's quality).

    PYTHONPATH=.:python python bench/realism_figure.py docs/synthetic_realism.png \
        [--seed 0 --scenes 0 1 --size 180x240]
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from nassd.data.synthetic.dataset import scene_frames  # noqa: E402
from nassd.data.synthetic.photometric import encode_jpeg  # noqa: E402
from nassd.data.synthetic.realism import Realism  # noqa: E402
from nassd.training.config import parse_size  # noqa: E402

COLUMNS = (("as before (directional light)", "none"), ("lights", "lights"),
           ("lights, photometric", "lights,photometric"))


def first_view(seed: int, index: int, height: int, width: int, realism: str) -> np.ndarray:
    _, frames = scene_frames(seed, index, 2, height, width, "photo", Realism.parse(realism))
    frame = frames[0]
    if "photometry" in frame:
        with Image.open(io.BytesIO(encode_jpeg(frame["image"],
                                               frame["photometry"].jpeg_quality))) as image:
            return np.asarray(image.convert("RGB"))
    return frame["image"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenes", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--size", type=parse_size, default=(180, 240), help="HxW")
    args = parser.parse_args(argv)
    height, width = args.size
    rows = len(args.scenes)
    figure, axes = plt.subplots(rows, len(COLUMNS), squeeze=False,
                                figsize=(len(COLUMNS) * width / 100, rows * height / 100 + 0.3),
                                dpi=100)
    for r, index in enumerate(args.scenes):
        for c, (title, realism) in enumerate(COLUMNS):
            ax = axes[r, c]
            ax.imshow(first_view(args.seed, index, height, width, realism), interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=8)
    figure.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.93, wspace=0.02, hspace=0.02)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
