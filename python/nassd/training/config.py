"""The training configuration: dataclasses, read from YAML, overridden by flags, saved with runs.

A YAML file mirrors the dataclasses (sections ``model``, ``data``, ``optim``, ``loss`` and the
top-level keys of :class:`TrainConfig`); every key is optional and an unknown key is an error
that names it. ``--set section.key=value`` (the value parsed as YAML) overrides any key, and the
named flags of ``nassd train`` override the common ones. The resolved configuration is written
next to the checkpoints and inside each of them, so evaluation rebuilds the same model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from nassd.runtime.atomic import atomic_write
from nassd.training.config_checks import check_ranges, check_types, coerce_setting, field_default

DATASETS = ("synthetic", "demon", "scannet", "sceneflow", "kitti")
AMP_MODES = ("none", "bf16", "fp16")
SCHEDULES = ("constant", "cosine", "step")
TRAIN_PARTS = ("all", "normals")
# Adam learning rates of the two stages (NAS paper §4: stage 1 2e-4, stage 2 1e-4).
STAGE_LR = {1: 2e-4, 2: 1e-4}


@dataclass
class ModelConfig:
    """Architecture of :class:`nassd.models.NASModel`; defaults are the authors' full widths."""

    stage: int = 1
    num_planes: int = 64
    mindepth: float = 0.5
    feature_channels: int = 32
    feature_base: int = 32
    feature_blocks: tuple = (3, 16, 3, 3)
    volume_channels: int = 32
    context_widths: tuple = (128, 128, 128, 96, 64, 32)
    nnet_channels: int = 32
    nnet_widths: tuple = (96, 96, 96, 64, 64, 32)
    nnet_dilations: tuple = (1, 2, 4, 6, 8, 1, 1)
    cost_mode: str = "concat"
    groups: int = 8
    with_nnet: bool = True
    consistency_base: int = 32
    consistency_levels: int = 4

    def build_kwargs(self) -> dict:
        """Keyword arguments of ``NASModel.build``."""
        return dataclasses.asdict(self)


@dataclass
class DataConfig:
    """Which data set to train on, and how samples are drawn from it."""

    dataset: str = "synthetic"
    path: str = ""
    split: str = "train"
    val_split: str = "test"
    num_sources: Optional[int] = 2
    crop: Optional[tuple] = None          # (h, w) random crop, K updated
    scale_range: tuple = (1.0, 1.25)      # random resize before the crop
    jitter: bool = True                   # photometric jitter (one draw per sample)
    require_normals: bool = False         # a sample without a normal file is an error
    batch_size: int = 4                   # per process
    workers: int = 0


@dataclass
class OptimConfig:
    """Adam and its learning-rate schedule; ``lr`` None means the stage's rate (STAGE_LR)."""

    lr: Optional[float] = None
    betas: tuple = (0.9, 0.999)
    weight_decay: float = 0.0
    schedule: str = "constant"
    warmup_steps: int = 0
    step_size: int = 10000                # "step": lr halves every step_size steps
    grad_clip: Optional[float] = None     # max gradient norm


@dataclass
class LossConfig:
    """Weights of ``L = L_z + λ_n L_n (+ λ_c L_c)``, ``L_z = H(Z_2) + λ_z H(Z_1)``
    (paper §3.4)."""

    lambda_z: float = 0.7
    lambda_n: float = 3.0
    lambda_c: float = 0.1


@dataclass
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    out_dir: str = "runs/nassd"
    steps: int = 10000
    seed: int = 0
    device: str = "auto"
    amp: str = "none"
    ops: str = "fused"
    # Memory: the efficient formulation of MVDNet (MVDNet(efficient=True)) and activation
    # checkpointing; None: on when training on a GPU, where memory limits the resolution --
    # for checkpointing, unless the step fits the card without it (nassd.training.memory_plan).
    efficient: Optional[bool] = None
    checkpoint_activations: Optional[bool] = None
    # Conv3d weights stored channels-last (NDHWC), so the 3D activations follow; same values.
    # None: on the CPU, where oneDNN trains the demo model 1.04-1.45x faster so
    # (bench/bench_cpu_train.py); off on a GPU, where it has not been measured for training.
    # The 2D weights stay contiguous here: with them channels-last, oneDNN's 1x1 weight-gradient
    # kernel (torch 2.13 CPU) sometimes spins forever or corrupts the heap (bench/RESULTS.md).
    channels_last: Optional[bool] = None
    # torch.backends.cudnn.benchmark: cuDNN times its algorithms once per convolution shape and
    # keeps the fastest. None: on for CUDA, where training crops have one shape (as DPSNet's
    # training does); the chosen algorithms are not bitwise repeatable.
    cudnn_benchmark: Optional[bool] = None
    accumulate: int = 1                   # micro-batches per optimizer step
    sync_bn: bool = False                 # SyncBatchNorm under DDP (CUDA only)
    init_from: Optional[str] = None       # weights to start from: stage 2 its MVDNet, stage 1 all
    # What stage 1 trains: "all", or "normals": NNet alone on the depth network of init_from,
    # whose depth outputs then stay exactly as they were (NASModel(normals_only=True)).
    train_part: str = "all"
    log_every: int = 10
    ckpt_every: int = 1000
    keep_last: int = 3
    val_every: int = 0                    # steps between validations on val_split (0: none)
    val_samples: int = 50
    skip_nonfinite: bool = False
    time_budget: Optional[float] = None   # seconds; stop (and checkpoint) when spent

    def memory(self, device) -> tuple[bool, bool]:
        """(checkpoint_activations, efficient) on ``device``, the unset ones by its type."""
        on_gpu = getattr(device, "type", str(device)) == "cuda"
        efficient = on_gpu if self.efficient is None else bool(self.efficient)
        checkpoint = (on_gpu if self.checkpoint_activations is None
                      else bool(self.checkpoint_activations))
        return checkpoint, efficient

    def channels_last_on(self, device) -> bool:
        """Whether the Conv3d weights are laid out channels-last on ``device``."""
        on_cpu = getattr(device, "type", str(device)) == "cpu"
        return on_cpu if self.channels_last is None else bool(self.channels_last)

    def cudnn_benchmark_on(self, device) -> bool:
        """Whether cuDNN autotunes its convolutions on ``device``."""
        on_gpu = getattr(device, "type", str(device)) == "cuda"
        return on_gpu if self.cudnn_benchmark is None else bool(self.cudnn_benchmark)

    @property
    def lr(self) -> float:
        return self.optim.lr if self.optim.lr is not None else STAGE_LR[self.model.stage]

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first setting that cannot work."""
        check_types(self)
        check_ranges(self)
        checks = [
            (self.model.stage in (1, 2), f"model.stage must be 1 or 2, got {self.model.stage}"),
            (self.data.dataset in DATASETS,
             f"data.dataset must be one of {', '.join(DATASETS)}, got {self.data.dataset!r}"),
            (self.amp in AMP_MODES, f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}"),
            (self.ops in ("fused", "reference"),
             f"ops must be fused or reference, got {self.ops!r}"),
            (self.optim.schedule in SCHEDULES,
             f"optim.schedule must be one of {', '.join(SCHEDULES)}, got {self.optim.schedule!r}"),
            (self.steps >= 1, f"steps must be >= 1, got {self.steps}"),
            (self.data.batch_size >= 1,
             f"data.batch_size must be >= 1, got {self.data.batch_size}"),
            (self.accumulate >= 1, f"accumulate must be >= 1, got {self.accumulate}"),
            (self.ckpt_every >= 1, f"ckpt_every must be >= 1, got {self.ckpt_every}"),
            (self.keep_last >= 1, f"keep_last must be >= 1, got {self.keep_last}"),
            (self.log_every >= 1, f"log_every must be >= 1, got {self.log_every}"),
            (self.data.crop is None or (len(self.data.crop) == 2 and
                                        all(c % 4 == 0 and c > 0 for c in self.data.crop)),
             f"data.crop must be (h, w), multiples of 4 (the features are at 1/4), "
             f"got {self.data.crop}"),
            (self.model.stage == 1 or self.model.with_nnet,
             "stage 2 needs normals: model.with_nnet must be true"),
            (self.train_part in TRAIN_PARTS, f"train_part must be one of "
             f"{', '.join(TRAIN_PARTS)}, got {self.train_part!r}"),
            (self.train_part == "all" or (self.model.stage == 1 and self.model.with_nnet),
             "train_part=normals trains NNet of a stage-1 model: it needs model.stage 1 and "
             "model.with_nnet true"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self) -> dict:
        return _plain(dataclasses.asdict(self))


def config_from_dict(values: dict, where: str = "config") -> TrainConfig:
    """A :class:`TrainConfig` from a nested dict; unknown keys and values of the wrong type
    raise ``ValueError`` naming them."""
    return _build(TrainConfig, values or {}, where)


def load_config(path: str | Path | None) -> TrainConfig:
    """Read a YAML configuration file (``None``: the defaults)."""
    if path is None:
        return TrainConfig()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--config {path}: no such file")
    try:
        values = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ValueError(f"--config {path}: not valid YAML ({error})") from error
    if values is not None and not isinstance(values, dict):
        raise ValueError(f"--config {path}: expected a mapping of settings, got "
                         f"{type(values).__name__}")
    return config_from_dict(values, str(path))


def apply_overrides(config: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Set dotted keys (``"model.num_planes": 32``); values of ``None`` are left alone."""
    values = config.to_dict()
    for dotted, value in overrides.items():
        if value is None:
            continue
        *sections, key = dotted.split(".")
        target = values
        for section in sections:
            if not isinstance(target.get(section), dict):
                raise ValueError(f"unknown setting {dotted!r}: no section {section!r}")
            target = target[section]
        if key not in target:
            raise ValueError(f"unknown setting {dotted!r}")
        target[key] = value
    return config_from_dict(values, "overrides")


def parse_set_option(text: str) -> tuple[str, Any]:
    """``"section.key=value"`` -> (``"section.key"``, value parsed as YAML)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--set {text!r}: expected KEY=VALUE, e.g. model.num_planes=32")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as error:
        raise ValueError(f"--set {text!r}: bad value ({error})") from error


def save_config(config: TrainConfig, path: str | Path) -> None:
    """Write the configuration as YAML, atomically (a full disk is ``atomic.DiskFullError``)."""
    with atomic_write(path, "w") as file:
        file.write(yaml.safe_dump(config.to_dict(), sort_keys=False))


def _build(cls, values: dict, where: str, prefix: str = "", source: Optional[str] = None):
    # where: the section for messages ("file: model"); prefix: the section as a dotted key
    # ("model."); source: the file or checkpoint the values come from, named in type errors.
    source = where if source is None else source
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected a mapping, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown setting(s) {', '.join(unknown)} "
                         f"(known: {', '.join(fields)})")
    kwargs = {}
    for name, value in values.items():
        default = field_default(fields[name])
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}: {name}", f"{prefix}{name}.",
                                  source)
        else:
            kwargs[name] = coerce_setting(value, fields[name], f"{prefix}{name}",
                                          "" if source in ("config", "overrides") else source)
    return cls(**kwargs)


def _plain(value):
    """Tuples as lists, so the dict is plain YAML and survives ``torch.load(weights_only=True)``."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` (e.g. ``96x128``) -> (H, W)."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"expected a size HxW such as 96x128, got {text!r}") from None
    if height < 1 or width < 1:
        raise ValueError(f"size must be positive, got {text!r}")
    return height, width


def flat_settings(values: dict, prefix: str = "") -> dict:
    """A nested settings dict as dotted keys: ``{"model": {"stage": 1}}`` ->
    ``{"model.stage": 1}``."""
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(flat_settings(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out
