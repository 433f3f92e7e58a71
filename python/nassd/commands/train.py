"""``nassd train``: the command-line front of :func:`nassd.training.train`.

Settings come from defaults, then ``--preset``, then the ``--init-from`` file's model settings,
then ``--config`` (YAML), then ``--set KEY=VALUE``, then the flags.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from nassd.commands.options import size_argument
from nassd.training.config import (AMP_MODES, DATASETS, TRAIN_PARTS, TrainConfig,
                                   apply_overrides, flat_settings, load_config,
                                   parse_set_option)
from nassd.training.loop import adopt_model_settings, train
from nassd.training.presets import PRESETS


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "train", help="train a model (stage 1 or 2); torchrun for several processes",
        description="Train NAS. Settings come from --preset, then --config (YAML), then --set "
                    "KEY=VALUE, then the flags below. Run under torchrun --nproc_per_node N "
                    "for DDP.")
    parser.add_argument("--preset", choices=sorted(PRESETS),
                        help="cpu: the demo's small model, batch 2 (0.65 s a step at 96x128 "
                             "on 2 cores); default: the paper's model, for a GPU")
    parser.add_argument("--config", type=Path, help="YAML configuration file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any setting, e.g. --set model.feature_base=16")
    parser.add_argument("--stage", type=int, choices=(1, 2), help="1: MVDNet; 2: + consistency")
    parser.add_argument("--init-from", help="checkpoint or exported model to start from: stage 2 takes its MVDNet "
                        "(the stage-1 result), stage 1 every weight (fine-tuning); the model "
                        "settings not given otherwise are the file's")
    parser.add_argument("--train-part", choices=TRAIN_PARTS, help="stage 1: all (default) or "
                        "normals (NNet alone; the --init-from model's depth stays as it was)")
    parser.add_argument("--dataset", choices=DATASETS, help="data set kind (default synthetic)")
    parser.add_argument("--data-path", help="data set folder")
    parser.add_argument("--num-sources", type=int, help="source views per sample")
    parser.add_argument("--require-normals", action="store_true", default=None,
                        help="make a training sample without a normal file an error")
    parser.add_argument("--crop", type=size_argument, help="random crop HxW (multiples of 4)")
    parser.add_argument("--batch-size", type=int, help="samples per process and micro-batch")
    parser.add_argument("--accumulate", type=int, help="micro-batches per optimizer step")
    parser.add_argument("--workers", type=int, help="data loader processes")
    parser.add_argument("--planes", type=int, help="depth hypotheses D (model.num_planes)")
    parser.add_argument("--mindepth", type=float, help="nearest plane depth (metres)")
    parser.add_argument("--lr", type=float, help="learning rate (default 2e-4 / 1e-4 by stage)")
    parser.add_argument("--steps", type=int, help="train until this optimizer step")
    parser.add_argument("--seed", type=int, help="seed of weights, data order and augmentation")
    parser.add_argument("--amp", choices=AMP_MODES, help="mixed precision (default none)")
    parser.add_argument("--ops", choices=("fused", "reference"),
                        help="nassd_ext kernels (default) or the pure-torch references")
    parser.add_argument("--checkpoint-activations", action=argparse.BooleanOptionalAction,
                        default=None, help="recompute activations in backward to save memory "
                                           "(default: on a GPU where a step would not fit "
                                           "without it)")
    parser.add_argument("--efficient", action=argparse.BooleanOptionalAction, default=None,
                        help="MVDNet's memory-efficient formulation of the same function "
                             "(default: on a GPU)")
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                        help="store the 3D convolutions' weights channels-last, same values "
                             "(default: on the CPU)")
    parser.add_argument("--cudnn-benchmark", action=argparse.BooleanOptionalAction, default=None,
                        help="let cuDNN time its convolution algorithms per shape and keep the "
                             "fastest (default: on a GPU)")
    parser.add_argument("--device", help="auto (default), cpu, cuda, cuda:1, ...")
    parser.add_argument("--sync-bn", action="store_true", default=None,
                        help="SyncBatchNorm across DDP processes (CUDA)")
    parser.add_argument("--out-dir", help="run folder (default runs/nassd)")
    parser.add_argument("--resume", nargs="?", const="latest", metavar="CHECKPOINT",
                        help="continue a run: from CHECKPOINT, or the latest one of --out-dir")
    parser.add_argument("--ckpt-every", type=int, help="steps between checkpoints")
    parser.add_argument("--keep-last", type=int, help="step checkpoints kept (plus best.pt)")
    parser.add_argument("--log-every", type=int, help="steps between log rows")
    parser.add_argument("--val-every", type=int, help="steps between validations (0: never)")
    parser.add_argument("--skip-nonfinite", action="store_true", default=None,
                        help="skip a batch whose loss is NaN/inf instead of stopping")
    parser.add_argument("--time-budget", type=float, help="stop after this many seconds")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    show_config_defaults(parser)
    parser.set_defaults(func=run_train)
    return parser


# Flag (argparse dest) -> the setting it overrides.
FLAG_KEYS = {
    "stage": "model.stage", "init_from": "init_from", "train_part": "train_part",
    "dataset": "data.dataset", "data_path": "data.path", "num_sources": "data.num_sources",
    "require_normals": "data.require_normals", "crop": "data.crop",
    "batch_size": "data.batch_size", "accumulate": "accumulate", "workers": "data.workers",
    "planes": "model.num_planes", "mindepth": "model.mindepth", "lr": "optim.lr",
    "steps": "steps", "seed": "seed", "amp": "amp", "ops": "ops",
    "checkpoint_activations": "checkpoint_activations", "efficient": "efficient",
    "channels_last": "channels_last", "cudnn_benchmark": "cudnn_benchmark", "device": "device",
    "sync_bn": "sync_bn", "out_dir": "out_dir", "ckpt_every": "ckpt_every",
    "keep_last": "keep_last", "log_every": "log_every", "val_every": "val_every",
    "skip_nonfinite": "skip_nonfinite", "time_budget": "time_budget",
}


def show_config_defaults(parser: argparse.ArgumentParser) -> None:
    """The flags default to None (unset: the configuration decides); their help shows the
    configuration's default instead, unless it already says it."""
    defaults = TrainConfig().to_dict()
    for action in parser._actions:
        key = FLAG_KEYS.get(action.dest)
        if key is None or "default" in (action.help or ""):
            continue
        value = defaults
        for part in key.split("."):
            value = value[part]
        if value is not None and value is not False and value != "":
            action.help = f"{action.help} (default {value})"


def file_settings(path) -> dict:
    """The settings a YAML file (already read by ``load_config``) sets, as dotted keys."""
    if path is None:
        return {}
    return flat_settings(yaml.safe_load(Path(path).read_text()) or {})


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults <- --preset <- the --init-from file's model <- --config <- --set <- flags."""
    config = load_config(args.config)
    from_file = file_settings(args.config)
    if args.preset:  # where a configuration starts: the file's own settings go over it
        config = apply_overrides(apply_overrides(TrainConfig(), PRESETS[args.preset]), from_file)
    sets = dict(parse_set_option(s) for s in args.set)
    config = apply_overrides(config, sets)
    flags = {key: getattr(args, dest) for dest, key in FLAG_KEYS.items()}
    flags["data.crop"] = list(args.crop) if args.crop else None
    config = apply_overrides(config, flags)
    if config.init_from and Path(config.init_from).is_file():  # a missing file: train() says so
        given = {*from_file, *sets, *(k for k, v in flags.items() if v is not None)}
        config = adopt_model_settings(config, config.init_from, given)
    return config


def run_train(args: argparse.Namespace) -> int:
    result = train(config_from_args(args), resume=args.resume, progress=not args.no_progress)
    if result.checkpoint is not None:
        note = f" ({result.stop_reason})" if result.stop_reason != "steps" else ""
        print(f"trained to step {result.step}{note}; last checkpoint {result.checkpoint}")
    # Stopped by a signal: the shell's convention, 128 + the signal number.
    return 0 if result.signal is None else 128 + result.signal
