"""Training: the two training stages of NAS, resumable, on one process or under torchrun.

Stage 1 trains MVDNet (depth + NNet normals) with ``L_z + λ_n L_n``, Adam 2e-4; stage 2 starts
from a stage-1 checkpoint (``--init-from``), adds the consistency module and ``λ_c L_c``, and
trains it with Adam 1e-4 (paper §4); in stage 1, ``--init-from`` fine-tunes every weight of a
trained model (a checkpoint or an exported one) with a fresh optimizer.
``torchrun --nproc_per_node N nassd train ...`` runs DistributedDataParallel; ``--batch-size`` is
per process, so the global batch is ``N * batch_size * accumulate``.

A run folder holds ``config.yaml``, ``checkpoints/step_*.pt`` (the last K) and ``best.pt``,
``train_log.csv`` (+ ``val_log.csv``) and ``tensorboard/``, and ``.lock`` while a run holds it
(training/run_folder.py: one run per folder). ``--resume`` restores the model, optimizer,
scheduler, scaler, RNG states and step; the data order is a function of the seed and the step
(data/datasets.py), so the resumed run sees the batches the uninterrupted one would have.

Failures stop the run loudly and lose as little as possible: SIGINT/SIGTERM finish the step
under way, save a checkpoint and exit (status 128 + signal); any other error saves the last
completed step on the way out (unless its weights are non-finite — those are never saved); a
data set whose first batches hold no usable ground-truth depth is an error; ``--skip-nonfinite``
skips steps with a non-finite loss or gradient and gives up after
:data:`MAX_CONSECUTIVE_SKIPS` in a row.
"""

from __future__ import annotations

import contextlib
import math
import random
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from nassd.data.datasets import (AugmentedDataset, ResizedDataset, SampleStream, build_dataset,
                                 network_size)
from nassd.evaluation.evaluator import evaluate_model
from nassd.models import NASModel
from nassd.models.inference import to_channels_last_3d, to_device
from nassd.runtime.distributed import DistContext, init_distributed, shutdown_distributed
from nassd.runtime.logging_utils import TrainLogger
from nassd.runtime.precision import autocast, grad_scaler
from nassd.runtime.progress import TrainProgress
from nassd.training.checkpoint import (CheckpointError, CheckpointManager, capture_rng_state,
                                       latest_checkpoint, load_checkpoint,
                                       newest_intact_checkpoint, nonfinite_entry,
                                       restore_rng_state)
from nassd.training.config import (TrainConfig, apply_overrides, config_from_dict, flat_settings,
                                   save_config)
from nassd.training.losses import NASLoss, depth_mask
from nassd.training.memory_plan import plan_checkpointing
from nassd.training.run_folder import locked_run_folder, run_folder_error

# Settings a resumed run may change; everything else comes from the checkpoint, so that the
# continuation is the same run.
RESUMABLE_CHANGES = ("steps", "time_budget", "log_every", "ckpt_every", "keep_last", "val_every",
                     "val_samples", "device", "ops", "checkpoint_activations", "efficient",
                     "channels_last", "cudnn_benchmark", "out_dir",
                     "skip_nonfinite")
_TERMS = ("total", "depth", "depth_init", "normal", "consistency")
# --skip-nonfinite gives up after this many skipped steps in a row: the model or the data is broken.
MAX_CONSECUTIVE_SKIPS = 5
# A run stops when this many batches from its start hold no usable ground-truth depth pixel.
NO_DEPTH_BATCHES = 5
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class NonFiniteLossError(RuntimeError):
    """The loss, gradients or weights became NaN or infinite (and could not be skipped)."""


class NoUsableDepthError(ValueError):
    """The training batches hold no ground-truth depth inside the model's sweep range."""


@dataclass
class TrainResult:
    out_dir: Path
    step: int                                   # the last step run (trained or skipped)
    losses: list = field(default_factory=list)  # total loss of each step of this call
    checkpoint: Optional[Path] = None           # the last checkpoint written
    stop_reason: str = "steps"                  # "steps", "time budget", "SIGINT" or "SIGTERM"
    skipped: int = 0                            # steps skipped for a non-finite loss or gradient
    signal: Optional[int] = None                # the signal that stopped the run


def build_model(config: TrainConfig, device="cpu", checkpoint: Optional[bool] = None) -> NASModel:
    """The untrained model of a configuration for ``device`` (its memory settings follow the
    device: :meth:`TrainConfig.memory`, or ``checkpoint`` where given); its initial weights
    follow from ``config.seed``."""
    torch.manual_seed(config.seed)
    default_checkpoint, efficient = config.memory(device)
    checkpoint = default_checkpoint if checkpoint is None else checkpoint
    model = NASModel.build(**config.model.build_kwargs(), ops=config.ops, checkpoint=checkpoint,
                           efficient=efficient, normals_only=config.train_part == "normals")
    if config.channels_last_on(device):
        to_channels_last_3d(model)
    return model


def lr_factor(config: TrainConfig, step: int) -> float:
    """Multiplier of the base learning rate after ``step`` optimizer steps."""
    warmup = min(1.0, (step + 1) / config.optim.warmup_steps) if config.optim.warmup_steps else 1.0
    if config.optim.schedule == "cosine":
        return warmup * 0.5 * (1 + math.cos(math.pi * min(step, config.steps) / config.steps))
    if config.optim.schedule == "step":
        return warmup * 0.5 ** (step // config.optim.step_size)
    return warmup


def adopt_model_settings(config: TrainConfig, path: str, given: set) -> TrainConfig:
    """The architecture of the weights to start from, so that fine-tuning a model needs no
    ``--set model.*`` flags: every model setting of the file's configuration that the command
    did not give itself (the stage is the command's)."""
    settings = load_checkpoint(path)["config"].get("model", {})
    current = config.to_dict()["model"]
    adopted = {f"model.{key}": value for key, value in settings.items()
               if key in current and key != "stage" and f"model.{key}" not in given
               and value != current[key]}
    if adopted:
        print(f"model settings from {path}: "
              + ", ".join(f"{key[len('model.'):]}={value}" for key, value in adopted.items()),
              flush=True)
    return apply_overrides(config, adopted)


def init_weights(model: NASModel, path: str, stage: int) -> int:
    """Start from the weights of a checkpoint or exported model (``--init-from``): stage 2 takes
    its MVDNet (the part stage 2 freezes); stage 1 takes every weight of the configured model,
    to fine-tune it (new data, a new learning rate) with a fresh optimizer at step 0. bf16 or
    fp16 weights of an exported model are widened to the model's float32. Returns the step the
    weights were trained to."""
    ckpt = load_checkpoint(path)
    target = model.mvdnet if stage == 2 else model
    prefix = "mvdnet." if stage == 2 else ""
    wanted = target.state_dict().keys()
    # A stage-2 file holds the consistency module too: stage 1 leaves it out.
    weights = {k[len(prefix):]: v for k, v in ckpt["model"].items()
               if k.startswith(prefix) and k[len(prefix):] in wanted}
    part = "MVDNet" if stage == 2 else "model"
    try:
        target.load_state_dict(weights)
    except RuntimeError as error:
        raise ValueError(f"--init-from {path}: its {part} does not match the configured model "
                         f"({str(error).splitlines()[0]}); use the same model settings") from error
    return int(ckpt["step"])


def resolve_resume(config: TrainConfig, resume: str) -> tuple[TrainConfig, dict, Path]:
    """The checkpoint to resume from and the configuration to continue with: the checkpoint's,
    with the :data:`RESUMABLE_CHANGES` taken from ``config`` (other differences are reported)."""
    if resume in ("latest", "auto"):
        try:
            path, ckpt = newest_intact_checkpoint(Path(config.out_dir) / "checkpoints")
        except FileNotFoundError as error:
            raise FileNotFoundError(f"--resume: {error}") from None
    else:
        path = Path(resume)
        ckpt = load_checkpoint(path)
    if int(ckpt["step"]) >= config.steps:
        raise ValueError(f"--resume: {path} is at step {ckpt['step']}, at or past --steps "
                         f"{config.steps}: nothing to train (raise --steps to continue)")
    saved = config_from_dict(ckpt["config"], f"{path}: config").to_dict()
    current = config.to_dict()
    for key in RESUMABLE_CHANGES:
        saved[key] = current[key]
    saved["data"]["workers"] = current["data"]["workers"]
    saved_flat = flat_settings(saved)
    ignored = [key for key, value in flat_settings(current).items() if saved_flat[key] != value]
    if ignored:
        warnings.warn(f"resuming {path}: keeping its settings of {', '.join(ignored)} "
                      "(a resumed run continues the run it saved)", stacklevel=2)
    return config_from_dict(saved, f"{path}: config"), ckpt, path


def _first_reason(error: Exception, limit: int = 300) -> str:
    """The first reason of ``load_state_dict``'s many-line error, shortened to ``limit``."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    reason = lines[1] if len(lines) > 1 else (lines or [type(error).__name__])[0]
    return reason if len(reason) <= limit else reason[:limit - 3] + "..."


def train(config: TrainConfig, resume: Optional[str] = None, progress: bool = True) -> TrainResult:
    """Train as ``config`` says; ``resume`` is a checkpoint path or ``"latest"`` (of out_dir).
    The main process holds the run folder (run_folder.py) from before it reads a checkpoint
    there until the run ends."""
    ckpt = path = None
    config.validate()
    context = init_distributed(config.device)
    try:
        with (locked_run_folder(config.out_dir) if context.is_main
              else contextlib.nullcontext()):
            if resume is not None:
                config, ckpt, path = resolve_resume(config, resume)
                config.validate()  # the checkpoint's settings, checked as the flags were
            elif latest_checkpoint(Path(config.out_dir) / "checkpoints") is not None:
                raise ValueError(f"--out-dir {config.out_dir} already holds the checkpoints of "
                                 "a run: continue it with --resume, or choose another --out-dir")
            return _Trainer(config, context, ckpt, progress, path).run()
    finally:
        shutdown_distributed(context)


class _Trainer:
    def __init__(self, config: TrainConfig, context: DistContext, ckpt: Optional[dict],
                 progress: bool, ckpt_path: Optional[Path]):
        self.config, self.context, self.progress = config, context, progress
        self.device = context.device
        self.out_dir = Path(config.out_dir)
        self.start_step = int(ckpt["step"]) if ckpt else 0
        self.completed = self.saved = self.start_step  # last step run / saved
        self.updating = False          # inside the optimizer update (a half-updated state)
        self.rng_after_step = None     # RNG states at the end of the last completed step
        self.stop_signal: Optional[int] = None
        self.no_depth = NO_DEPTH_BATCHES  # batches without usable depth still allowed
        self.observed_depth: Optional[tuple[float, float]] = None
        random.seed(config.seed + context.rank)
        np.random.seed(config.seed + context.rank)

        self.base = build_dataset(config.data.dataset, config.data.path, config.data.split,
                                  config.data.num_sources,
                                  require_normals=config.data.require_normals)
        if context.is_main:
            print(f"{self.base.samples_with_normals} of {len(self.base)} training samples "
                  "carry normals")
        if config.train_part == "normals" and self.base.samples_with_normals < len(self.base):
            # A batch without normals would have no gradient at all.
            raise ValueError(f"train_part=normals needs a normal map for every training sample: "
                             f"{len(self.base) - self.base.samples_with_normals} of data set "
                             f"{config.data.path} have none (nassd prepare-normals makes them)")
        dataset = AugmentedDataset(self.base, config.seed, config.data.crop,
                                   config.data.scale_range, config.data.jitter)
        per_step = config.data.batch_size * config.accumulate
        stream = SampleStream(len(dataset), config.seed, context.rank, context.world,
                              skip=self.start_step * per_step)
        if config.data.batch_size > stream.per_epoch:
            # A batch would hold samples twice (and a huge one takes minutes to build).
            raise ValueError(
                f"data.batch_size (--batch-size) {config.data.batch_size} is larger than the "
                f"{stream.per_epoch} training samples of data set {config.data.dataset!r} at "
                f"{config.data.path}" + (" per process" if context.world > 1 else "")
                + f": use at most {stream.per_epoch}")
        self.loader = torch.utils.data.DataLoader(
            dataset, batch_size=config.data.batch_size, sampler=stream,
            num_workers=config.data.workers, pin_memory=self.device.type == "cuda",
            # Its own generator: an iterator draws its workers' base seed from it, and from
            # the global RNG without one, which a resumed run would then draw once more than
            # the uninterrupted run (its saved RNG states would differ).
            generator=torch.Generator().manual_seed(config.seed + context.rank))
        self.val_data = self._validation_data() if context.is_main else None

        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = config.cudnn_benchmark_on(self.device)
        # A sign of life: on a CPU a full-width model's first step takes minutes.
        if context.is_main:
            print(f"building the model (stage {config.model.stage}, "
                  f"{config.model.num_planes} planes) on {self.device}", flush=True)
        self.model = build_model(config, self.device, self._checkpointing()).to(self.device)
        if ckpt is None and not config.init_from:
            if config.model.stage == 2:
                raise ValueError("stage 2 trains the consistency module on a trained MVDNet: "
                                 "give the stage-1 checkpoint with --init-from")
            if config.train_part == "normals":
                raise ValueError("train_part=normals trains NNet on a trained depth network: "
                                 "give the model with --init-from")
        if ckpt is None and config.init_from:  # a resumed run has its own weights
            trained = init_weights(self.model, config.init_from, config.model.stage)
            if context.is_main:
                part = "MVDNet" if config.model.stage == 2 else "weights"
                print(f"{part} from {config.init_from} (trained {trained} steps)", flush=True)
        trainable = {id(p) for p in self.model.trainable_parameters()}
        for p in self.model.parameters():  # DDP must only wait for gradients that will come
            p.requires_grad_(id(p) in trainable)
        if context.enabled and config.sync_bn and self.device.type == "cuda":
            self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
        self.net = self.model
        if context.enabled:
            has_normals = "normal" in self.base[0]
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=config.model.with_nnet and not has_normals)

        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=config.lr, betas=tuple(config.optim.betas),
                                          weight_decay=config.optim.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(config, s))
        self.scaler = grad_scaler(self.device, config.amp)
        self.loss_fn = NASLoss(config.model.mindepth, config.model.num_planes,
                               config.loss.lambda_z, config.loss.lambda_n, config.loss.lambda_c,
                               ops=config.ops)
        if ckpt is not None:
            self._restore(ckpt, ckpt_path)

    def _checkpointing(self) -> Optional[bool]:
        """Unset on a GPU: off when the step fits the card without it
        (nassd.training.memory_plan), the same on every rank; otherwise the configuration's
        choice (None)."""
        config = self.config
        if config.checkpoint_activations is not None or self.device.type != "cuda":
            return None
        # Without a crop the samples keep their own size (rounded to multiples of 4): the first
        # one stands for all.
        size = (tuple(config.data.crop) if config.data.crop
                else network_size(*self.base[0]["ref_image"].shape[-2:]))
        plan = plan_checkpointing(config, self.device, config.memory(self.device)[1], size=size)
        checkpoint = self.context.any(plan.checkpoint)
        if self.context.is_main:
            print(f"activation checkpointing {plan.reason}"
                  + (" (on: another rank has less)" if checkpoint and not plan.checkpoint else ""))
        return checkpoint

    def _validation_data(self):
        if not self.config.val_every:
            return None
        data = self.config.data
        try:
            base = build_dataset(data.dataset, data.path, data.val_split, data.num_sources)
        except FileNotFoundError as error:
            raise ValueError(f"--val-every needs the {data.val_split!r} split: {error}") from error
        return ResizedDataset(base)

    def _restore(self, ckpt: dict, path: Path) -> None:
        try:
            self.model.load_state_dict(ckpt["model"])
        except RuntimeError as error:
            raise CheckpointError(f"checkpoint {path}: its weights do not fit the model of its "
                                  f"own config ({_first_reason(error)}); it cannot be "
                                  "resumed") from error
        try:
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            if self.scaler is not None and ckpt.get("scaler"):
                self.scaler.load_state_dict(ckpt["scaler"])
        except (KeyError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"checkpoint {path}: its optimizer state does not fit the "
                                  f"model ({str(error).splitlines()[0]}); it cannot be "
                                  "resumed") from error
        restore_rng_state(ckpt["rng"])

    def _state(self, rng: Optional[dict] = None) -> dict:
        return {"config": self.config.to_dict(), "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler is not None else None,
                "rng": rng if rng is not None else capture_rng_state()}

    def _save(self, manager: CheckpointManager, step: int, metric: Optional[float],
              rng: Optional[dict] = None) -> Path:
        bad = nonfinite_entry(self.model.state_dict())
        if bad is not None:
            raise NonFiniteLossError(f"the weights are non-finite at step {step} ({bad}): "
                                     "they are not saved; the last checkpoint written is kept")
        path = manager.save(self._state(rng), step, metric)
        self.saved = step
        return path

    def _save_on_the_way_out(self, manager: CheckpointManager, result: TrainResult,
                             error: BaseException) -> None:
        """After an error, save the last completed step if it is not saved yet and sound."""
        if self.updating or self.completed <= self.saved or isinstance(error, NoUsableDepthError):
            return
        try:
            result.checkpoint = self._save(manager, self.completed, None, self.rng_after_step)
        except (NonFiniteLossError, OSError, RuntimeError) as failure:
            tqdm.write(f"no checkpoint saved on the way out: {failure}")
        else:
            tqdm.write(f"saved {result.checkpoint} (step {self.completed}) before stopping; "
                       "continue with --resume")

    @contextlib.contextmanager
    def _stop_on_signals(self):
        """SIGINT/SIGTERM: finish the step under way, checkpoint and stop; a second one acts at
        once (the previous handler)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {}

        def stop(signum, frame):
            self.stop_signal = signum
            signal.signal(signum, previous[signum])

        for signum in _STOP_SIGNALS:
            previous[signum] = signal.signal(signum, stop)
        try:
            yield
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    def run(self) -> TrainResult:
        with self._stop_on_signals():
            return self._run()

    def _run(self) -> TrainResult:
        config, context = self.config, self.context
        main = context.is_main
        result = TrainResult(self.out_dir, self.start_step)
        manager = logger = None
        if main:
            try:
                self.out_dir.mkdir(parents=True, exist_ok=True)
                save_config(config, self.out_dir / "config.yaml")
                manager = CheckpointManager(self.out_dir / "checkpoints", config.keep_last)
                logger = TrainLogger(self.out_dir, self.start_step if self.start_step else None)
            except OSError as error:  # a full disk, a folder made read-only meanwhile
                raise run_folder_error(self.out_dir, error) from error
        if main:
            budget = (f" or {config.time_budget:.0f} s" if config.time_budget is not None else "")
            print(f"training steps {self.start_step + 1} to {config.steps}{budget}", flush=True)
        bar = TrainProgress(config.steps, self.start_step, config.time_budget,
                            main and self.progress)
        batches = iter(self.loader)
        started = time.perf_counter()
        interval: list[float] = []
        validation: Optional[float] = None
        self.model.train()
        consecutive_skips = 0
        try:
            for step in range(self.start_step + 1, config.steps + 1):
                step_start = time.perf_counter()
                terms = self._step(step, batches)
                self.completed = result.step = step
                self.rng_after_step = capture_rng_state()
                if terms is None:
                    result.skipped += 1
                    bar.update(step)
                    consecutive_skips += 1
                    if consecutive_skips >= MAX_CONSECUTIVE_SKIPS:
                        raise NonFiniteLossError(
                            f"{consecutive_skips} steps in a row skipped for non-finite values "
                            f"(to step {step}): the model or the data is broken; the last "
                            "checkpoint with finite weights is kept")
                else:
                    consecutive_skips = 0
                    result.losses.append(terms["total"])
                    interval.append(terms["total"])
                    bar.update(step, loss=f"{terms['total']:.4f}",
                               lr=f"{self.scheduler.get_last_lr()[0]:.1e}")
                if main and terms is not None and (step % config.log_every == 0
                                                   or step == config.steps):
                    seconds = time.perf_counter() - step_start
                    logger.log(step, {**terms, "lr": self.scheduler.get_last_lr()[0],
                                      "samples_per_s": self._samples_per_step() / seconds,
                                      "elapsed_s": time.perf_counter() - started})
                if terms is not None:
                    self._check_depth(step, terms["usable_depth"])
                if self.val_data is not None and step % config.val_every == 0:
                    validation = self._validate(step, logger)
                out_of_time = (config.time_budget is not None
                               and time.perf_counter() - started > config.time_budget)
                stopping = context.any(out_of_time or self.stop_signal is not None)
                if step % config.ckpt_every == 0 or step == config.steps or stopping:
                    # best.pt: lowest validation Abs Rel, else lowest mean training loss
                    # since the previous checkpoint.
                    metric = validation if validation is not None else (
                        float(np.mean(interval)) if interval else None)
                    interval = []
                    if main:
                        result.checkpoint = self._save(manager, step, metric)
                    context.barrier()
                if stopping:
                    result.signal = self.stop_signal
                    result.stop_reason = ("time budget" if self.stop_signal is None
                                          else signal.Signals(self.stop_signal).name)
                    break
        except BaseException as error:
            if main:
                self._save_on_the_way_out(manager, result, error)
            raise
        finally:
            bar.close()
            if logger is not None:
                logger.close()
        return result

    def _samples_per_step(self) -> int:
        return self.config.data.batch_size * self.config.accumulate * self.context.world

    def _step(self, step: int, batches) -> Optional[dict]:
        """One optimizer step over ``accumulate`` micro-batches; None if skipped (non-finite).

        A step that is skipped or fails leaves every buffer as it was: the forward passes of
        its micro-batches have already moved BatchNorm's running statistics (to NaN, for a
        non-finite input), and the next check, or the checkpoint saved on the way out, would
        find them."""
        buffers = [b.detach().clone() for b in self.model.buffers()]
        try:
            terms = self._update(step, batches)
        except BaseException:
            self._restore_buffers(buffers)
            raise
        if terms is None:
            self._restore_buffers(buffers)
        return terms

    def _restore_buffers(self, saved: list) -> None:
        with torch.no_grad():
            for buffer, value in zip(self.model.buffers(), saved):
                buffer.copy_(value)

    def _update(self, step: int, batches) -> Optional[dict]:
        config = self.config
        self.optimizer.zero_grad(set_to_none=True)
        sums = dict.fromkeys(_TERMS, 0.0)
        usable = 0.0
        for micro in range(config.accumulate):
            batch = to_device(next(batches), self.device)
            usable += self._usable_depth(batch["depth"]) / config.accumulate
            last = micro == config.accumulate - 1
            sync = (self.net.no_sync() if self.context.enabled and not last
                    else contextlib.nullcontext())
            with sync:
                with autocast(self.device, config.amp):
                    output = self.net(batch["ref_image"], batch["src_images"], batch["K"],
                                      batch["src_T_ref"])
                terms = self.loss_fn(output, batch["depth"], batch.get("normal"), batch["K"])
                total = terms["total"]
                if self.context.any(not bool(torch.isfinite(total.detach()))):
                    return self._non_finite(step, "loss", f"micro-batch {micro}", batch, terms)
                loss = total / config.accumulate
                (self.scaler.scale(loss) if self.scaler is not None else loss).backward()
            for key in _TERMS:
                sums[key] += float(terms[key].detach()) / config.accumulate
        # A finite loss can still have non-finite gradients, and one such update poisons every
        # weight. GradScaler (fp16) skips those steps itself and lowers its scale.
        if self.scaler is None and self.context.any(self._nonfinite_gradient() is not None):
            return self._non_finite(step, f"gradient of {self._nonfinite_gradient()}",
                                    "the step's last micro-batch", batch, terms)
        if config.optim.grad_clip:
            if self.scaler is not None:
                self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(
                [p for p in self.model.parameters() if p.requires_grad], config.optim.grad_clip)
        self.updating = True
        stepped = True
        if self.scaler is not None:
            scale = self.scaler.get_scale()
            self.scaler.step(self.optimizer)
            self.scaler.update()
            # update() lowers the scale exactly when step() skipped the update (inf/NaN
            # gradients): the schedule then waits too, so that it counts updates made.
            stepped = self.scaler.get_scale() >= scale
        else:
            self.optimizer.step()
        if stepped:
            self.scheduler.step()
        self.updating = False
        values = self.context.mean(torch.tensor([sums[k] for k in _TERMS] + [usable],
                                                dtype=torch.float64)).tolist()
        return {**dict(zip(_TERMS, values)), "usable_depth": values[-1]}

    def _usable_depth(self, depth: torch.Tensor) -> float:
        """The fraction of ground-truth pixels inside the sweep range (those the loss sees);
        when it is 0, the range of the finite positive depths is kept for the error message."""
        fraction = float(depth_mask(depth, self.loss_fn.mindepth,
                                    self.loss_fn.maxdepth).float().mean())
        if fraction == 0:
            known = depth[torch.isfinite(depth) & (depth > 0)]
            self.observed_depth = ((float(known.min()), float(known.max())) if known.numel()
                                   else None)
        return fraction

    def _check_depth(self, step: int, usable: float) -> None:
        """Warn of a batch without usable depth; stop if the run has met none from its start."""
        if usable > 0:
            self.no_depth = None  # usable depth was met: later empty batches only warn
            return
        lo, hi = self.loss_fn.mindepth, self.loss_fn.maxdepth
        if self.context.is_main:
            tqdm.write(f"warning: step {step}: no usable ground-truth depth in the batch "
                       f"(finite, in [{lo:g}, {hi:g}] m): it trains nothing")
        if self.no_depth is None:
            return
        self.no_depth -= 1
        if self.no_depth > 0 and step < self.config.steps:
            return
        data = self.config.data
        seen = (f"their finite positive depths span [{self.observed_depth[0]:g}, "
                f"{self.observed_depth[1]:g}]" if self.observed_depth
                else "they hold no finite positive depth at all")
        raise NoUsableDepthError(
            f"data set {data.dataset!r} at {data.path}: none of the first "
            f"{step - self.start_step} batches has ground-truth depth the loss can use (finite, "
            f"in [mindepth, D*mindepth] = [{lo:g}, {hi:g}] m); {seen}. Depth in millimetres? "
            "Check the depth files, or set --mindepth and --planes to the scene's range")

    def _nonfinite_gradient(self) -> Optional[str]:
        """The first parameter whose gradient holds NaN or inf, or None (one sync per call)."""
        named = [(n, p.grad) for n, p in self.model.named_parameters() if p.grad is not None]
        if not named or bool(torch.stack([torch.isfinite(g).all() for _, g in named]).all()):
            return None
        return next(n for n, g in named if not bool(torch.isfinite(g).all()))

    def _non_finite(self, step: int, what: str, where: str, batch: dict, terms: dict) -> None:
        samples = ", ".join(self._describe(int(i)) for i in batch["index"].tolist())
        values = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in terms.items())
        message = (f"non-finite {what} at step {step} ({where}, epoch "
                   f"{int(batch['epoch'][0])}): {values}; batch samples: {samples}")
        if not self.config.skip_nonfinite:
            raise NonFiniteLossError(message + ". Check these samples' ground truth, lower the "
                                     "learning rate or use --amp none; --skip-nonfinite skips "
                                     "such batches.")
        if self.context.is_main:
            tqdm.write(f"skipping: {message}")
        self.optimizer.zero_grad(set_to_none=True)
        return None

    def _describe(self, index: int) -> str:
        """A sample as a user can find it: scene folder and frame where the data set says."""
        entry = getattr(self.base, "samples", None)
        if entry is not None and index < len(entry):
            item = entry[index]
            scene = getattr(item[0], "path", item[0])
            frames = getattr(item[0], "frames", None)
            frame = frames[item[1]] if frames is not None else item[1]
            return f"#{index} ({scene}, frame {frame})"
        return f"#{index}"

    def _validate(self, step: int, logger: Optional[TrainLogger]) -> Optional[float]:
        if self.val_data is None:
            return None
        mindepth = self.config.model.mindepth
        report = evaluate_model(self.model, self.val_data, self.device,
                                (mindepth, mindepth * self.config.model.num_planes),
                                amp=self.config.amp, max_samples=self.config.val_samples,
                                progress=False, desc="validate")
        self.model.train()
        values = report.summary.get("all", {})
        logger.log(step, {k: v for k, v in values.items() if k != "images"}, validation=True)
        return values.get("abs_rel")
