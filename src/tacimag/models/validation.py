"""Range checks of configuration numbers, shared by the stage-1 and stage-2 configs.

Each raises ValueError with one line naming the field, the rule and the value,
so a bad setting is refused before anything is written to disk. No torch import.
"""

from __future__ import annotations

import math
import numbers


def check_int(name: str, value, minimum: int, maximum: int | None = None) -> None:
    """``value`` is an integer (not a bool) in ``minimum..maximum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")


def check_float(name: str, value, *, above: float | None = None, at_least: float | None = None,
                below: float | None = None, at_most: float | None = None) -> None:
    """``value`` is a finite real number within the given (open or closed) bounds."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if above is not None and not value > above:
        raise ValueError(f"{name} must be > {above}, got {value}")
    if at_least is not None and not value >= at_least:
        raise ValueError(f"{name} must be >= {at_least}, got {value}")
    if below is not None and not value < below:
        raise ValueError(f"{name} must be < {below}, got {value}")
    if at_most is not None and not value <= at_most:
        raise ValueError(f"{name} must be <= {at_most}, got {value}")


def check_ints(name: str, values, minimum: int = 1, length: int | None = None) -> None:
    """``values`` is a non-empty sequence (of ``length`` items) of integers >= ``minimum``."""
    try:
        items = tuple(values)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of integers, got {values!r}") from None
    if not items or (length is not None and len(items) != length):
        count = f"{length}" if length is not None else "at least one"
        raise ValueError(f"{name} must hold {count} integer(s), got {values!r}")
    for item in items:
        if isinstance(item, bool) or not isinstance(item, numbers.Integral) or item < minimum:
            raise ValueError(f"{name} must hold integers >= {minimum}, got {values!r}")


def check_diffusion_fields(config) -> None:
    """DDPM training steps and DDIM inference steps of a diffusion config."""
    check_int("num_train_timesteps", config.num_train_timesteps, 1)
    check_int("num_inference_steps", config.num_inference_steps, 1, config.num_train_timesteps)


def check_training_fields(config) -> None:
    """The optimisation fields both stages and distillation share (``keep_checkpoints``
    and ``val_fraction`` where present)."""
    check_int("steps", config.steps, 1)
    check_int("batch_size", config.batch_size, 1)
    check_float("lr", config.lr, above=0.0)
    check_float("weight_decay", config.weight_decay, at_least=0.0)
    check_int("warmup_steps", config.warmup_steps, 0)
    check_float("ema_power", config.ema_power, above=0.0)
    check_int("checkpoint_every", config.checkpoint_every, 1)
    check_int("val_every", config.val_every, 1)
    if hasattr(config, "keep_checkpoints"):
        check_int("keep_checkpoints", config.keep_checkpoints, 1)
    if hasattr(config, "val_fraction"):
        check_float("val_fraction", config.val_fraction, at_least=0.0, below=1.0)
    # numpy's seeded generators take non-negative seeds only
    check_int("seed", config.seed, 0)
