"""Types and ranges of the training settings (config.py), checked before anything runs.

A wrong type or an out-of-range value is refused with one line naming the key and what it must
be: a string learning rate would only fail deep inside Adam, and a negative warm-up, gradient
clip or time budget would train silently wrong (a negative learning rate, reversed gradients,
a run that stops after one step).

Numbers may be written as strings: YAML 1.1 (PyYAML) reads ``1e-4`` and ``1e4``, without a
decimal point, as strings, so a string that parses as the number is taken as that number.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

_KINDS = {"int": int, "float": float, "str": str, "bool": bool, "tuple": tuple}
_EXPECTED = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
# The element type of a tuple setting whose default does not show it (None).
_ITEM_KINDS = {"data.crop": int}


def coerce_setting(value: Any, field: dataclasses.Field, key: str, where: str = "") -> Any:
    """``value`` as the type of ``field`` (declared as ``int``, ``Optional[float]``, ...);
    ``ValueError`` naming ``key`` (dotted) and the expected type when it is not one."""
    annotation = str(field.type)
    optional = annotation.startswith("Optional[")
    kind = _KINDS[annotation[len("Optional["):-1] if optional else annotation]
    if value is None and optional:
        return None
    if kind is tuple:
        item = _ITEM_KINDS.get(key) or type(field_default(field)[0])
        if not isinstance(value, (list, tuple)):
            raise _type_error(key, value, f"a list of {_plural(item)}", optional, where)
        return tuple(_coerce(v, item, f"{key}[{i}]", False, where) for i, v in enumerate(value))
    return _coerce(value, kind, key, optional, where)


def check_types(config, prefix: str = "") -> None:
    """Every setting of a configuration (dataclasses, nested) has its declared type."""
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            check_types(value, f"{prefix}{field.name}.")
        else:
            coerce_setting(value, field, f"{prefix}{field.name}")


def check_ranges(config) -> None:
    """Raise ``ValueError`` naming the first setting outside the values that can work."""
    model, data, optim, loss = config.model, config.data, config.optim, config.loss
    sizes = {f"model.{name}": getattr(model, name)
             for name in ("feature_channels", "feature_base", "volume_channels", "nnet_channels",
                          "groups", "consistency_base", "consistency_levels")}
    for name in ("feature_blocks", "context_widths", "nnet_widths", "nnet_dilations"):
        sizes.update({f"model.{name}[{i}]": v for i, v in enumerate(getattr(model, name))})
    checks = [
        (model.num_planes >= 2, "model.num_planes must be >= 2", model.num_planes),
        (_positive(model.mindepth), "model.mindepth must be a finite depth > 0 (metres)",
         model.mindepth),
        *((value >= 1, f"{key} must be >= 1", value) for key, value in sizes.items()),
        *((_non_negative(getattr(loss, name)), f"loss.{name} must be a finite number >= 0",
           getattr(loss, name)) for name in ("lambda_z", "lambda_n", "lambda_c")),
        (optim.lr is None or _positive(optim.lr),
         "optim.lr (--lr) must be a finite learning rate > 0, or null for the stage's rate",
         optim.lr),
        (len(optim.betas) == 2 and all(0 <= b < 1 for b in optim.betas),
         "optim.betas must be two numbers in [0, 1)", list(optim.betas)),
        (_non_negative(optim.weight_decay), "optim.weight_decay must be a finite number >= 0",
         optim.weight_decay),
        (optim.warmup_steps >= 0, "optim.warmup_steps must be >= 0 (0: no warm-up)",
         optim.warmup_steps),
        (optim.step_size >= 1, "optim.step_size must be >= 1 (steps between halvings)",
         optim.step_size),
        (optim.grad_clip is None or _positive(optim.grad_clip),
         "optim.grad_clip must be a finite gradient norm > 0, or null for no clipping",
         optim.grad_clip),
        (data.num_sources is None or data.num_sources >= 1,
         "data.num_sources (--num-sources) must be >= 1, or null for all other frames",
         data.num_sources),
        (len(data.scale_range) == 2 and _positive(data.scale_range[0])
         and math.isfinite(data.scale_range[1]) and data.scale_range[0] <= data.scale_range[1],
         "data.scale_range must be two finite scales 0 < low <= high", list(data.scale_range)),
        (data.workers >= 0, "data.workers (--workers) must be >= 0", data.workers),
        (config.val_every >= 0, "val_every (--val-every) must be >= 0 (0: no validation)",
         config.val_every),
        (config.val_samples >= 1, "val_samples must be >= 1", config.val_samples),
        (config.time_budget is None or config.time_budget > 0,  # NaN fails too
         "time_budget (--time-budget) must be > 0 seconds, or null for none",
         config.time_budget),
    ]
    for ok, message, value in checks:
        if not ok:
            raise ValueError(f"{message}, got {value!r}")


def _coerce(value: Any, kind: type, key: str, optional: bool, where: str) -> Any:
    if kind in (str, bool):
        if isinstance(value, kind):
            return value
        raise _type_error(key, value, _EXPECTED[kind], optional, where)
    number = value
    if isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            raise _type_error(key, value, _EXPECTED[kind], optional, where) from None
    if isinstance(number, bool) or not isinstance(number, (int, float)):
        raise _type_error(key, value, _EXPECTED[kind], optional, where)
    if kind is float:
        return float(number)
    if isinstance(number, float) and not (math.isfinite(number) and number.is_integer()):
        raise _type_error(key, value, _EXPECTED[kind], optional, where)
    return int(number)


def _type_error(key: str, value: Any, expected: str, optional: bool, where: str) -> ValueError:
    place = f" (in {where})" if where else ""
    return ValueError(f"{key} must be {expected}{' or null' if optional else ''}, "
                      f"got {value!r}{place}")


def _plural(kind: type) -> str:
    return {int: "integers", float: "numbers"}[kind]


def _positive(value: float) -> bool:
    return math.isfinite(value) and value > 0


def _non_negative(value: float) -> bool:
    return math.isfinite(value) and value >= 0


def field_default(field: dataclasses.Field):
    """The default value of a dataclass field (a fresh one for a default factory)."""
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return field.default
