"""Loss curves of ``nassd train``: the efficient path against the reference path, same seed.

Writes a synthetic data set (``nassd synth``), then trains the same model twice with the same
seed, data order and augmentation, in float32:

- ``reference``: ``--ops reference --no-efficient --no-checkpoint-activations`` (the authors'
  formulation on the pure-torch ops);
- ``efficient``: ``--ops fused --efficient --checkpoint-activations``.

Both compute the same function, so the losses differ by rounding alone: float atomics in the
kernels' backward and TF32 convolutions on a GPU make them drift apart slowly. The check: the
first ``--first`` losses agree to ``--first-rtol`` relative, and the mean of the last 10 losses
within ``--final-rtol``. Writes ``loss_curve.json`` (every loss, the check, the commands),
``loss_curve.png`` (both curves and their relative difference) under ``--out``; the exit status
is 0 when the check passes.

    # GPU (about 2 minutes on an H100):
    PYTHONPATH=.:python python bench/loss_curve.py --device cuda --out $OUT/loss-curve
    # CPU check at a tiny size:
    PYTHONPATH=.:python python bench/loss_curve.py --device cpu --tiny --steps 3 --first 3 \\
        --size 32x48 --scenes 3 --out build/loss-curve
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Dict, List

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402
from nassd.cli import main as nassd  # noqa: E402
from nassd.runtime.logging_utils import read_csv_log  # noqa: E402

PATHS = {
    "reference": ["--ops", "reference", "--no-efficient", "--no-checkpoint-activations"],
    "efficient": ["--ops", "fused", "--efficient", "--checkpoint-activations"],
}
# The full layer structure at widths a CPU trains in a fraction of a second per step.
TINY = {"feature_channels": 8, "feature_base": 4, "feature_blocks": [1, 1, 1, 1],
        "volume_channels": 4, "context_widths": [4] * 6, "nnet_channels": 4,
        "nnet_widths": [4] * 6}


def train_command(args, data: Path, out: Path, path: str) -> List[str]:
    command = ["train", "--dataset", "synthetic", "--data-path", str(data), "--steps",
               str(args.steps), "--seed", str(args.seed), "--device", args.device, "--amp", "none",
               "--batch-size", str(args.batch_size), "--planes", str(args.planes),
               "--log-every", "1", "--ckpt-every", str(args.steps), "--no-progress",
               "--out-dir", str(out / path), *PATHS[path]]
    for key, value in (TINY.items() if args.tiny else ()):
        command += ["--set", f"model.{key}={json.dumps(value)}"]
    return command


def check(losses: Dict[str, List[float]], first: int, first_rtol: float,
          final_rtol: float) -> Dict:
    """The agreement of the two curves: first losses step by step, and the final mean."""
    ref, eff = losses["reference"], losses["efficient"]
    if len(ref) != len(eff) or len(ref) < first:
        raise ValueError(f"the runs logged {len(ref)} and {len(eff)} losses; {first} needed")
    rel = [abs(e - r) / abs(r) for r, e in zip(ref, eff)]
    tail = min(10, len(ref))
    final_ref, final_eff = sum(ref[-tail:]) / tail, sum(eff[-tail:]) / tail
    final_rel = abs(final_eff - final_ref) / abs(final_ref)
    first_max = max(rel[:first])
    return dict(first=first, first_max_rel=first_max, first_rtol=first_rtol,
                first_ok=first_max <= first_rtol, final_steps=tail, final_reference=final_ref,
                final_efficient=final_eff, final_rel=final_rel, final_rtol=final_rtol,
                final_ok=final_rel <= final_rtol, relative_difference=rel,
                ok=first_max <= first_rtol and final_rel <= final_rtol)


def plot(losses: Dict[str, List[float]], result: Dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    steps = range(1, len(losses["reference"]) + 1)
    for name, style in (("reference", "-"), ("efficient", "--")):
        top.plot(steps, losses[name], style, label=name)
    top.set_ylabel("training loss")
    top.legend()
    bottom.semilogy(steps, [max(r, 1e-12) for r in result["relative_difference"]])
    bottom.axhline(result["first_rtol"], color="gray", lw=0.8)
    bottom.set_xlabel("step")
    bottom.set_ylabel("|efficient - reference| / reference")
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> Dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--out", type=Path, required=True, help="folder for data, runs, results")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", default="96x128", help="HxW of the synthetic images")
    parser.add_argument("--scenes", type=int, default=24)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--planes", type=int, default=32)
    parser.add_argument("--first", type=int, default=20, help="losses compared step by step")
    parser.add_argument("--first-rtol", type=float, default=1e-3)
    parser.add_argument("--final-rtol", type=float, default=0.05)
    parser.add_argument("--tiny", action="store_true", help="small widths (CPU check)")
    args = parser.parse_args(argv)
    height, width = (int(v) for v in args.size.lower().split("x"))
    data = args.out / "data"
    if not (data / "train.txt").exists():
        if nassd(["synth", str(data), "--scenes", str(args.scenes), "--height", str(height),
                  "--width", str(width), "--seed", str(args.seed)]) != 0:
            raise SystemExit("nassd synth failed")
    losses, commands = {}, {}
    for path in PATHS:
        command = train_command(args, data, args.out, path)
        commands[path] = "nassd " + " ".join(command)
        print(commands[path], flush=True)
        if nassd(command) != 0:
            raise SystemExit(f"nassd train ({path}) failed")
        losses[path] = [row["total"] for row in read_csv_log(args.out / path / "train_log.csv")]
    result = check(losses, args.first, args.first_rtol, args.final_rtol)
    record = dict(facts={"commit": _timing.git_commit(), "device": args.device,
                         "command": "python bench/loss_curve.py " + " ".join(
                             argv if argv is not None else sys.argv[1:])},
                  commands=commands, losses=losses, check=result)
    tmp = args.out / "loss_curve.json.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, args.out / "loss_curve.json")
    plot(losses, result, args.out / "loss_curve.png")
    print(f"first {result['first']} losses: max relative difference {result['first_max_rel']:.2e} "
          f"(limit {result['first_rtol']:g}): {'ok' if result['first_ok'] else 'FAILED'}")
    print(f"mean of the last {result['final_steps']}: reference {result['final_reference']:.5f}, "
          f"efficient {result['final_efficient']:.5f}, relative difference "
          f"{result['final_rel']:.2%} (limit {result['final_rtol']:.0%}): "
          f"{'ok' if result['final_ok'] else 'FAILED'}")
    return record


if __name__ == "__main__":
    sys.exit(0 if main()["check"]["ok"] else 1)
