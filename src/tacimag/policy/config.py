"""Configuration of the touch-informed Diffusion Policy (stage 2), with presets.

Timing (n_obs_steps = 2, horizon = 16, n_action_steps = 8)::

    step:        t-1   t    t+1  ...  t+7  t+8  ...  t+15
    observed:     o    o
    predicted:         a    a    ...  a    a    ...  a      (16 actions)
    executed:          a    a    ...  a                     (the first 8)

The policy sees the observations of the last two steps (camera, tactile from
its source, proprioception), predicts 16 actions starting at the current step,
executes the first 8, then observes again.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

# --tactile: (representation, source)
TACTILE_CONFIGS = {
    "vision": (None, "none"),
    "rgb_real": ("tacrgb", "real"),
    "ff_real": ("tacff", "real"),
    "rgb_imag": ("tacrgb", "imagined"),
    "ff_imag": ("tacff", "imagined"),
}


@dataclass(frozen=True)
class PolicyConfig:
    """Stage-2 policy and training settings.

    Model:
        tactile: one of ``TACTILE_CONFIGS``: which representation the policy
            gets and from where (none, the measured signal, or the frozen
            imagination model run online on each observation step).
        cameras: dataset keys of the cameras the policy reads, each through its
            own image encoder (None: the task's camera). Diffusion Policy's
            real tasks read a wrist and a scene camera together; on the
            insertion tasks the front camera tells the correction's direction
            to 7-9 degrees where the wrist tells it to 21-28 (docs/tasks.md).
        state_keys: the proprioception keys the policy reads (None: every one the
            store has, ``data.frames.state_keys``). Relative position actions need
            ``ee_pos``, relative rotations ``ee_quat``. Leaving ``ee_quat`` out
            makes a policy read its turn from the cameras: with it, a policy can
            copy the turn under way from the orientation it observes (in every
            demonstration the yaw moves one way from 0), and learns the
            direction from the image only at each episode's first step.
        encoder: ``small`` (CPU) or ``resnet18`` (GroupNorm), for each camera
            and, for TacRGB, the tactile image (the same architecture for real
            and imagined TacRGB).
        pool: how the image encoders end: ``spatial_softmax`` (keypoints, as
            Diffusion Policy; keeps where things are) or ``mean``.
        image_size: every camera image is resized to this (H, W) before the crop
            (None: the dataset's resolution). 64 x 64 costs ~half of 96 x 96.
        force_field_pool: how the TacFF encoder ends: ``mean`` (a global
            average; the default) or ``flatten`` (keeps where on the pad the
            force is; ``policy.model.ForceFieldEncoder``).
        force_field_input: what the TacFF encoder reads: the standardised field
            (``linear``; the default) or its ``asinh``. Standardised by the
            dataset's per-channel mean and std, a pressed taxel reaches hundreds
            of standard deviations (pih: shear up to 330); asinh keeps sign and
            order and grows only logarithmically beyond 1.
            Measured (docs/results.md, section 10): on ``pih`` neither option
            helped (ff_real 7/60 with ``flatten`` against 13/60 with ``mean``;
            10/60 with ``asinh`` against 13/60 without), and with both the
            ``sorting`` demo's ff_real policy fell from 39/60 to 16/60 (placed
            37%); so both stay options, off by default.
        position_actions: what the policy predicts for the action's x, y, z:
            ``relative`` (the default: the commanded positions of the horizon,
            relative to the TCP at the query; ``policy.actions``) or ``delta``
            (the env's action as recorded: a move of the commanded position).
            ``relative`` needs ``ee_target_pos`` in the data (every simulator
            store has it; imported datasets train with ``delta``). Measured on
            ``pih`` (docs/results.md, section 12): vision 27/60 -> 38/60,
            ff_real 26/60 -> 41/60.
        rotation_actions: the same for the rotation: ``delta`` (the env's
            turn; the default) or ``relative`` (the commanded orientations of
            the horizon, rotation vectors relative to the TCP's orientation at
            the query; ``policy.actions``).
        crop: random-crop fraction for the camera (centre crop at inference).
        tactile_image_size: TacRGB is resized to this (H, W) before encoding.
        n_obs_steps, horizon, n_action_steps: see the module docstring.
        down_dims: widths of the temporal U-Net (quick 32-64-128 keeps an
            ``ff_imag`` query at batch 1 within ~100 ms on 2 CPU cores; paper
            256-512-1024 as Diffusion Policy).
        num_train_timesteps: DDPM steps; num_inference_steps: DDIM steps per
            query (the paper's 10).
        prediction_type: what the U-Net predicts: ``sample`` (the clean action
            sequence; quick) or ``epsilon`` (the noise, as Diffusion Policy and
            the paper; paper preset). Measured on sorting, 4 demonstrations,
            1,500 steps: ``sample`` replays 4/5 of its own initial states with
            open-loop error 0.03-0.09, ``epsilon`` 0/5 with errors above the
            mean-action baseline (docs/results.md).
        imagination_samples: for ``*_imag`` training, how many imagined
            samples of every dataset frame the frozen model draws once, in
            large batches, before training (each training batch picks one per
            frame); 0 runs the frozen model on every batch, as the paper's
            code does. Rollouts and deployment always imagine online, from
            cameras and proprioception only.
        tactile_swap: the fraction of every training batch whose tactile input
            is another batch element's (all its observation steps), so that the
            policy cannot trust touch blindly; 0 (the default) swaps nothing.
            The validation loss (the training loss on held-out episodes, random
            crops and all) swaps too; rollouts never do. Measured
            (docs/results.md, section 16): on ``pih``, ``ff_imag`` policies
            lean on an imagined field that carries nothing the camera does not
            and fell 13 points below vision over six seeds; with 0.5 they came
            back to vision's level (74% against 75% on two seeds) without going
            above it. On ``usb`` (section 32), where the ff_real policies fell 24
            points below vision, 0.5 took them from 11.6% to 43.3% over three
            seeds, +8.0 [+1.6, +14.3] over vision; on ``plug`` with its lead-in
            (section 34) from 45.3% to 82.0%, −3.6 against vision. On ``bulb``
            (section 33), where touch alone tells home, it kept most of real
            touch's gain (+13.1 against +16.0 over vision, three seeds). On ``sorting``,
            where touch tells the ball, 0.5 cost part of the gain (real touch
            53/60 -> 42/60, imagined 47/60 -> 39/60, one seed each), so it is
            off by default.
    Training:
        steps, batch_size, lr, weight_decay, warmup_steps, ema_power,
        mixed_precision, val_every, checkpoint_every, keep_checkpoints (the
        last N kept; evaluation uses them), val_fraction, seed.
    """

    tactile: str = "vision"
    cameras: tuple[str, ...] | None = None
    state_keys: tuple[str, ...] | None = None
    encoder: str = "small"
    pool: str = "spatial_softmax"
    image_size: tuple[int, int] | None = (64, 64)
    force_field_pool: str = "mean"
    force_field_input: str = "linear"
    position_actions: str = "relative"
    rotation_actions: str = "delta"
    crop: float = 0.9
    tactile_image_size: tuple[int, int] = (60, 80)
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    down_dims: tuple[int, ...] = (32, 64, 128)
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    prediction_type: str = "sample"
    imagination_samples: int = 4
    tactile_swap: float = 0.0

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 200
    ema_power: float = 0.75
    mixed_precision: str = "no"
    val_every: int = 200
    checkpoint_every: int = 200
    keep_checkpoints: int = 10
    val_fraction: float = 0.1
    seed: int = 0

    @classmethod
    def quick(cls, tactile: str = "vision", **overrides) -> PolicyConfig:
        return replace(cls(tactile=tactile), **overrides)

    @classmethod
    def paper(cls, tactile: str = "vision", **overrides) -> PolicyConfig:
        base = cls(tactile=tactile, encoder="resnet18", image_size=None, prediction_type="epsilon",
                   imagination_samples=0,
                   tactile_image_size=(120, 160),
                   down_dims=(256, 512, 1024), steps=100000, lr=1e-4, warmup_steps=500,
                   mixed_precision="bf16", val_every=5000, checkpoint_every=5000)
        return replace(base, **overrides)

    @classmethod
    def preset(cls, name: str, tactile: str, **overrides) -> PolicyConfig:
        presets = {"quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name](tactile, **overrides)

    @property
    def modality(self) -> str | None:
        return TACTILE_CONFIGS[self.tactile][0]

    @property
    def source(self) -> str:
        return TACTILE_CONFIGS[self.tactile][1]

    def validate(self) -> None:
        """Refuse impossible settings (ValueError, one line) before anything is built."""
        from tacimag.models.validation import (
            check_diffusion_fields,
            check_float,
            check_int,
            check_ints,
            check_training_fields,
        )

        if self.tactile not in TACTILE_CONFIGS:
            raise ValueError(f"--tactile must be one of {', '.join(TACTILE_CONFIGS)}, "
                             f"got {self.tactile!r}")
        if self.cameras is not None and (
                not self.cameras or len(set(self.cameras)) != len(self.cameras)
                or not all(isinstance(c, str) and c for c in self.cameras)):
            raise ValueError(f"cameras must be distinct camera keys, got {self.cameras!r}")
        if self.state_keys is not None:
            if len(set(self.state_keys)) != len(self.state_keys) or not all(
                    isinstance(k, str) and k for k in self.state_keys):
                raise ValueError(f"state_keys must be distinct keys, got {self.state_keys!r}")
            needed = {"ee_pos": self.position_actions == "relative",
                      "ee_quat": self.rotation_actions == "relative"}
            for key, needs in needed.items():
                if needs and key not in self.state_keys:
                    kind = "position" if key == "ee_pos" else "rotation"
                    raise ValueError(f"relative {kind} actions are relative to the observed "
                                     f"{key}: state_keys must include it")
        check_float("crop", self.crop, above=0.0, at_most=1.0)
        if self.image_size is not None:
            check_ints("image_size", self.image_size, length=2)
        check_ints("tactile_image_size", self.tactile_image_size, length=2)
        check_int("n_obs_steps", self.n_obs_steps, 1)
        check_int("horizon", self.horizon, 1)
        check_int("n_action_steps", self.n_action_steps, 1)
        check_ints("down_dims", self.down_dims)
        check_diffusion_fields(self)
        check_training_fields(self)
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError("n_action_steps must be in 1..horizon")
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(f"horizon {self.horizon} must be divisible by "
                             f"{2 ** (len(self.down_dims) - 1)} for down_dims {self.down_dims}")
        if self.imagination_samples < 0:
            raise ValueError(f"imagination_samples must be >= 0, got {self.imagination_samples}")
        if not 0.0 <= self.tactile_swap < 1.0:
            raise ValueError(f"tactile_swap must be in [0, 1), got {self.tactile_swap}")
        if self.tactile_swap and self.source == "none":
            raise ValueError("tactile_swap needs a tactile input; --tactile vision has none")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError("prediction_type must be 'epsilon' or 'sample'")
        choices = {"force_field_input": ("asinh", "linear"),
                   "force_field_pool": ("flatten", "mean"),
                   "position_actions": ("delta", "relative"),
                   "rotation_actions": ("delta", "relative")}
        for name, allowed in choices.items():
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"{name} must be {' or '.join(map(repr, allowed))}, "
                                 f"got {value!r}")
        if self.mixed_precision not in ("no", "bf16"):
            raise ValueError("mixed_precision must be 'no' or 'bf16'")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PolicyConfig:
        from tacimag.models.checkpoint import config_from_dict

        # saved before these fields existed: those policies read the standardised
        # force field as it was and averaged it (today's defaults, spelt out so
        # that changing a default never changes what an old file loads as)
        data = {"force_field_pool": "mean", "force_field_input": "linear",
                "position_actions": "delta", "rotation_actions": "delta", **data}
        if "camera" in data:  # saved when a policy read one camera
            camera = data.pop("camera")
            data["cameras"] = None if camera is None else [camera]
        return config_from_dict(cls, data, ("down_dims", "tactile_image_size", "image_size",
                                            "cameras", "state_keys"))
