"""A copy of a model file that sweeps another number of depth planes: the same weights, its
config's ``model.num_planes`` changed and the checksum made again.

    PYTHONPATH=.:python python bench/with_planes.py MODEL OUT PLANES

No weight depends on the plane count (``model_from_checkpoint``'s ``num_planes``, which the
commands' ``--planes`` passes, says why), so OUT scores what ``--planes PLANES`` gives with
MODEL; as a file it can be scored beside others (``bench/score_model.py --against``) or shipped.
"""
from __future__ import annotations

import argparse

from nassd.commands.options import planes_argument
from nassd.training.checkpoint import load_checkpoint, save_checkpoint


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model")
    parser.add_argument("out")
    parser.add_argument("planes", type=planes_argument)
    args = parser.parse_args(argv)
    ckpt = load_checkpoint(args.model)  # a dict of its own, read from the file
    was = ckpt["config"]["model"]["num_planes"]
    ckpt["config"]["model"]["num_planes"] = args.planes
    save_checkpoint(ckpt, args.out)  # the checksum made again over the new config
    print(f"wrote {args.out}: {args.model} at {args.planes} planes (trained at {was})")


if __name__ == "__main__":
    main()
