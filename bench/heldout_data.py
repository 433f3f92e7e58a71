"""The held-out views of the model tables in bench/RESULTS.md, written alone: the test split
(the last ``--test`` scenes) of ``nassd synth OUT --scenes N --views 3 --height 240 --width 320
--seed 0 --textures photo [--realism all]``, without rendering its training scenes.

    PYTHONPATH=.:python python bench/heldout_data.py OUT [--realism all] [--scenes 300] \
        [--test 60] [--workers 2]

Scene k depends only on (seed, k) (python/nassd/data/synthetic/dataset.py), so these are the
same files as the full data set's test scenes; OUT/test.txt names them (train.txt is empty).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from nassd.data.synthetic.dataset import write_scenes
from nassd.data.synthetic.realism import Realism


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("--realism", default="none")
    parser.add_argument("--scenes", type=int, default=300, help="scenes of the full data set")
    parser.add_argument("--test", type=int, default=60, help="its test scenes (20%%: 60 of 300)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", default="240x320", help="HxW")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if not 0 < args.test < args.scenes:
        parser.error(f"--test must be in 1..{args.scenes - 1}, got {args.test}")
    height, width = (int(v) for v in args.size.split("x"))
    out = Path(args.out)
    names = write_scenes(out, range(args.scenes - args.test, args.scenes), 3, height, width,
                         args.seed, "photo", max(1, args.workers), Realism.parse(args.realism))
    (out / "train.txt").write_text("")
    (out / "test.txt").write_text("".join(f"{n}\n" for n in names))
    print(f"wrote the {len(names)} test scenes {names[0]}..{names[-1]} to {out}")


if __name__ == "__main__":
    main()
