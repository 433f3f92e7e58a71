"""Training: settings (``config``), the paper's losses (``losses``), the two-stage loop
(``loop``), checkpoints (``checkpoint``, ``compact_checkpoint``), activation checkpointing
plans (``memory_plan``), the shipped model (``shipped``) and the demo (``demo``)."""
from nassd.training.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint
from nassd.training.config import TrainConfig
from nassd.training.loop import TrainResult, build_model, train

__all__ = ["CheckpointError", "TrainConfig", "TrainResult", "build_model", "load_checkpoint",
           "model_from_checkpoint", "train"]
