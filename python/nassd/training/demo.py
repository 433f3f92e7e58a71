"""The demo (``nassd demo``): synthesise scenes, train a small model briefly, evaluate it, draw pictures.

The whole pipeline in a few minutes on a CPU: it writes random synthetic rooms (exact depth,
normals and poses), scores the untrained model on the held-out scenes (and on a DeMoN folder
with ``--demon-dir``), trains a narrow MVDNet for the time budget, scores it again, and writes
``metrics.json`` (untrained and trained, side by side), ``summary.png`` (one test image: input,
ground truth, the untrained and the trained prediction, and the metrics table), ``pictures/``
(per test image: reference, depth, normals, error; ``synthetic_untrained``: the untrained
model's on the summary's image) and ``viz/`` (the diagnostics of ``nassd viz``). The budget
covers all of it: what follows training is priced from the costs measured before it
(:func:`after_training_seconds`). Each training demo trains into a new ``run/``, ``run_2/``, ...

The model is the full architecture with small widths (feature_base 8, 32 planes) and a learning
rate of 1e-3 rather than the paper's 2e-4: a demo of minutes, not a reproduction of the paper.

``--pretrained MODEL`` skips training: it scores a trained model (a checkpoint or an exported
model, compact_checkpoint.py) against the untrained model of the same configuration, at
240x320 (the size of the scenes the shipped models are trained on: a training crop keeps their
focal length, so the crop size is not the image size) and on photographic scenes unless
``--size`` / ``--textures`` say otherwise, and draws its pictures — what a trained model does, in seconds to a minute.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Optional

import torch

from nassd.data.datasets import ResizedDataset, build_dataset, describe_sample
from nassd.data.synthetic import write_synthetic_dataset
from nassd.evaluation.evaluator import (EvalReport, evaluate_model, format_table, picture_writer,
                                        write_report)
from nassd.models.inference import run_model, to_device
from nassd.pictures.figure_options import figure_caption
from nassd.runtime.distributed import choose_device
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.training.config import TrainConfig, apply_overrides, config_from_dict
from nassd.training.loop import build_model, train
from nassd.training.shipped import checkpoint_or_shipped

DEMO_MODEL = {"model.num_planes": 32, "model.mindepth": 0.5, "model.feature_channels": 16,
              "model.feature_base": 8, "model.feature_blocks": [1, 1, 1, 1],
              "model.volume_channels": 8, "model.context_widths": [16] * 6,
              "model.nnet_channels": 8, "model.nnet_widths": [16] * 6}
EVAL_BATCH = 4  # images per forward pass when scoring
# Figures drawn after training besides the per-image pictures: the five of viz/ (overview,
# probability offsets and row, distributions, NNet slices) and the summary, which costs about
# two prediction figures (measured: bench/RESULTS.md, "CPU threads").
AFTER_TRAINING_FIGURES = 5 + 2
# Steps that show the model learning: the default budget (180 s) trains about this many on this
# project's 2-core VM when it is quiet (bench/RESULTS.md, "CPU threads").
ENOUGH_STEPS = 250
# Metrics printed for the untrained and the trained model.
SHOWN = ("abs_rel", "abs_diff", "rmse", "delta_1_25", "normal_mean", "normal_pct_30")


def demo_config(data_dir: Path, out_dir: Path, steps: int, seed: int, device: str, ops: str,
                time_budget: Optional[float]) -> TrainConfig:
    return apply_overrides(TrainConfig(), {
        **DEMO_MODEL, "data.dataset": "synthetic", "data.path": str(data_dir),
        "data.num_sources": 2, "data.batch_size": 2, "data.jitter": False, "optim.lr": 1e-3,
        "steps": steps, "seed": seed, "device": device, "ops": ops, "out_dir": str(out_dir),
        "log_every": 5, "ckpt_every": max(steps, 1), "keep_last": 1, "time_budget": time_budget})


def new_run_dir(out_dir: Path) -> Path:
    """``out_dir/run``, or ``run_2``, ``run_3``, ... when earlier demos' runs are there: an
    earlier run (its checkpoints) is never overwritten or deleted."""
    run_dir, number = out_dir / "run", 1
    while run_dir.exists():
        number += 1
        run_dir = out_dir / f"run_{number}"
    if number > 1:
        print(f"earlier runs kept in {out_dir}; this one trains into {run_dir}")
    return run_dir


def after_training_seconds(eval_seconds: float, eval_batches: int, figure_seconds: float,
                           figures: int, build_seconds: float) -> float:
    """The time to keep for what follows the training loop, from costs measured before it.

    Scoring the trained model costs what scoring the untrained one did; each figure what the
    measured one did. The loop stops at the first step that ends past its budget, and the first
    step is slower than the rest (allocations, kernel choices): two steps are kept for them. A
    training step, batch 2 forward and backward (about 3 forwards), costs about 1.5 evaluation
    batches of 4 images. Building the model again (for training, and for loading the
    checkpoint) and the training data costs about three builds. 10% over that, for the noise of
    a busy machine.
    """
    step = 1.5 * eval_seconds / max(eval_batches, 1)
    return 1.1 * (eval_seconds + figures * figure_seconds + 2 * step + 3 * build_seconds)


def make_data(data_dir: Path, scenes: int, size: tuple[int, int], seed: int,
              textures: str = "solid") -> None:
    """Write the synthetic scenes unless the same ones are already there."""
    marker = data_dir / "demo_data.json"
    wanted = {"scenes": scenes, "size": list(size), "seed": seed, "views": 3,
              "textures": textures}
    if marker.is_file() and json.loads(marker.read_text()) == wanted:
        return
    write_synthetic_dataset(data_dir, scenes, 3, size[0], size[1], seed, test_fraction=0.25,
                            textures=textures)
    marker.write_text(json.dumps(wanted))


def comparison(untrained: dict[str, EvalReport], trained: dict[str, EvalReport]) -> str:
    """Untrained vs trained side by side, per data set."""
    results = {}
    for name in trained:
        results[f"{name} untrained"] = untrained[name].summary.get("all", {})
        results[f"{name} trained"] = trained[name].summary.get("all", {})
    return format_table(results, SHOWN, "model")


def busy_hint(steps: int, train_seconds: float, seconds: float) -> Optional[str]:
    """What to do when the budget trained fewer than ENOUGH_STEPS: the machine's load and the
    budget that trains ENOUGH_STEPS at the speed this demo ran at; None when enough ran.

    A busy CPU is shared by its runnable threads: with 4 other busy processes on 2 cores the
    demo's two threads get about a third of the machine, and each step takes about three times
    as long (bench/RESULTS.md), so more budget is the only remedy."""
    if steps <= 0 or steps >= ENOUGH_STEPS:
        return None
    step_seconds = train_seconds / steps
    needed = seconds + (ENOUGH_STEPS - steps) * step_seconds
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"only {steps} steps ({step_seconds:.1f} s a step) fitted in the budget (load average "
            f"{load:.1f} on {cores} cores); about {ENOUGH_STEPS} show the model learning: "
            f"--budget-seconds {math.ceil(needed / 10) * 10}")


def improved(before: dict, after: dict) -> bool:
    """Whether the trained depth is better than the untrained one on Abs Rel."""
    return after.get("abs_rel", float("inf")) < before.get("abs_rel", float("inf"))


def demo(out_dir: Path, *, budget_seconds: float = 180.0, steps: int = 100000, scenes: int = 24,
         size: Optional[tuple[int, int]] = None, textures: Optional[str] = None,
         pretrained=None, demon_dir: Optional[Path] = None, pictures: int = 4,
         figure_format: str = "png", seed: int = 0, device: str = "auto", ops: str = "fused",
         progress: bool = True) -> dict:
    """The demo of the module docstring, into ``out_dir``; returns what ``metrics.json`` holds
    besides the results (steps, seconds, whether the trained model is better, checkpoint).

    ``pretrained``: None trains a model; True scores the shipped model; a path scores that
    checkpoint or exported model.
    """
    # matplotlib loads when the demo runs, not with the CLI (figure_options.py)
    from nassd.pictures.figures import prediction_figure, save_figure, summary_figure
    from nassd.pictures.inside import draw_all

    start = time.perf_counter()

    def say(what: str) -> None:  # a sign of life between the bars: what is being done, when
        print(f"[{time.perf_counter() - start:4.0f} s] {what}", flush=True)

    device_name = device
    if pretrained is not None:
        pretrained_path = checkpoint_or_shipped(
            None if pretrained is True else pretrained, "demo --pretrained")
        pretrained_ckpt = load_checkpoint(pretrained_path)
        config = config_from_dict(pretrained_ckpt["config"], f"{pretrained_path}: config")
        size = size or (240, 320)
        textures = textures or "photo"
        config = apply_overrides(config, {"device": device_name, "ops": ops})
    else:
        size, textures = size or (64, 96), textures or "solid"
    data_dir = out_dir / "data"
    make_data(data_dir, scenes, size, seed, textures)
    say(f"synthetic scenes in {data_dir}")
    if pretrained is None:
        run_dir = new_run_dir(out_dir)
        config = demo_config(data_dir, run_dir, steps, seed, device_name, ops, None)
    device = choose_device(device_name)
    mindepth = config.model.mindepth
    depth_range = (mindepth, mindepth * config.model.num_planes)
    datasets = {"synthetic": ResizedDataset(build_dataset("synthetic", data_dir, "test", 2),
                                            tuple(size))}
    if demon_dir is not None:
        datasets["demon"] = ResizedDataset(build_dataset("demon", demon_dir, "test", None),
                                           tuple(size))

    def evaluate_all(model, label: str, draw: bool, checkpoint=None,
                     step=None) -> dict[str, EvalReport]:
        reports = {}
        for name, dataset in datasets.items():
            callback = (picture_writer(out_dir / "pictures", name, pictures, figure_format,
                                       lambda i, d=dataset: figure_caption(
                                           checkpoint, step, describe_sample(d, i)))
                        if draw else None)
            reports[name] = evaluate_model(model, dataset, device, depth_range, progress=progress,
                                           desc=f"{label} {name}", on_prediction=callback,
                                           batch_size=EVAL_BATCH)
        return reports

    say("building the model")
    build_start = time.perf_counter()
    untrained_model = build_model(config, device).to(device)
    build_seconds = time.perf_counter() - build_start
    shown = datasets["synthetic"][0]  # the summary figure's image
    shown_batch = to_device({k: v[None] for k, v in shown.items()
                             if isinstance(v, torch.Tensor)}, device)
    before = run_model(untrained_model.eval(), shown_batch)
    say("scoring the untrained model")
    eval_start = time.perf_counter()
    untrained = evaluate_all(untrained_model, "untrained", draw=False)
    eval_seconds = time.perf_counter() - eval_start
    if pretrained is None:
        # One figure's cost, measured on the untrained model's prediction of the summary's
        # image (kept: pictures/synthetic_untrained.png), prices the figures drawn after training.
        figure_start = time.perf_counter()
        save_figure(prediction_figure(shown, before), out_dir / "pictures" / "synthetic_untrained",
                    figure_format)
        figure_seconds = time.perf_counter() - figure_start
        figures = sum(min(pictures, len(d)) for d in datasets.values()) + AFTER_TRAINING_FIGURES
        batches = sum(math.ceil(len(d) / EVAL_BATCH) for d in datasets.values())
        reserve = after_training_seconds(eval_seconds, batches, figure_seconds, figures,
                                         build_seconds)
        budget = budget_seconds - (time.perf_counter() - start) - reserve
        if budget <= 0:
            raise ValueError(
                f"--budget-seconds {budget_seconds:g} leaves no time to train: scoring, "
                f"{figures} figures and the rest take about {reserve:.0f} s on this machine "
                f"now; give more, or fewer --pictures")
        say(f"training for up to {budget:.0f} s")
        train_start = time.perf_counter()
        result = train(apply_overrides(config, {"time_budget": budget}), progress=progress)
        train_seconds = time.perf_counter() - train_start
        budget_stopped = result.stop_reason == "time budget"
        say(f"trained {result.step} steps")
        checkpoint, steps = result.checkpoint, result.step
        model, _ = model_from_checkpoint(load_checkpoint(checkpoint), ops=ops,
                                         path=checkpoint)
    else:
        checkpoint, steps = pretrained_path, int(pretrained_ckpt["step"])
        model, _ = model_from_checkpoint(pretrained_ckpt, ops=ops, path=checkpoint)
        train_seconds, budget_stopped = None, False
    say("scoring the trained model, drawing its pictures")
    trained = evaluate_all(model.to(device), "trained", True, checkpoint, steps)
    say("drawing the diagnostics (viz/)")
    caption = figure_caption(checkpoint, steps, describe_sample(datasets["synthetic"], 0))
    draw_all(model, shown, out_dir / "viz", device, ops, fmt=figure_format, caption=caption)
    say("drawing the summary")
    summary = save_figure(summary_figure(
        shown, before, run_model(model, shown_batch),
        {f"{name} {state}": reports[name].summary.get("all", {})
         for name in trained for state, reports in (("untrained", untrained),
                                                    ("trained", trained))}, caption),
        out_dir / "summary", figure_format)

    if pretrained is None:
        print(f"\ntrained {steps} steps (batch {config.data.batch_size}); "
              f"first loss {result.losses[0]:.3f}, last {result.losses[-1]:.3f}\n")
    else:
        print(f"\npretrained model {checkpoint}: {steps} steps, commit "
              f"{pretrained_ckpt.get('commit') or 'unknown'}\n")
    print(comparison(untrained, trained))
    verdicts = {name: improved(untrained[name].summary.get("all", {}),
                               trained[name].summary.get("all", {})) for name in trained}
    for name, better in verdicts.items():
        print(f"{name}: the trained model is {'better' if better else 'NOT better'} than the "
              f"untrained one on Abs Rel")
    summaries = {f"{name}/{state}": reports[name].summary
                 for name in trained for state, reports in (("untrained", untrained),
                                                            ("trained", trained))}
    rows = {f"{name}/trained": trained[name].rows for name in trained}
    seconds = time.perf_counter() - start
    hint = busy_hint(steps, train_seconds, seconds) if budget_stopped else None
    if hint:
        print(hint)
    facts = {"steps": steps, "seconds": seconds, "train_seconds": train_seconds,
             "improved": verdicts, "checkpoint": str(checkpoint), "pretrained": pretrained is not None,
             "device": str(device), "threads": torch.get_num_threads()}
    json_path, _ = write_report(out_dir, summaries, rows, facts)
    print(f"\n{time.perf_counter() - start:.0f} s in all. Metrics: {json_path}; pictures: "
          f"{out_dir / 'pictures'}; checkpoint: {checkpoint}")
    print(f"Summary figure (input, ground truth, untrained and trained prediction, metrics): "
          f"{summary}")
    return facts
