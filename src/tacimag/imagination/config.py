"""Configuration of the tactile imagination model (stage 1), with presets.

``quick`` fits a 2-core CPU (small conv encoder, small denoisers, low internal
TacRGB resolution); ``paper`` follows the paper's settings (ResNet-18-GN on
the camera image, the authors' optimiser and EMA) for GPUs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from tacimag.models.encoders import POOLS
from tacimag.models.validation import (
    check_diffusion_fields,
    check_float,
    check_int,
    check_ints,
    check_training_fields,
)

MODALITIES = ("tacff", "tacrgb")
DATASET_KEY = {"tacff": "tactile_ff", "tacrgb": "tactile_rgb"}
SAMPLER_SPACINGS = ("leading", "trailing")


@dataclass(frozen=True)
class ImaginationConfig:
    """Stage-1 model and training settings.

    Model:
        modality: ``tacff`` (10x14x3 force field) or ``tacrgb`` (sensor image).
        camera: dataset key of the conditioning camera; ``None`` = the task's
            camera recorded in the dataset (wrist for contact tasks, front for
            sorting).
        encoder: ``small`` (CPU) or ``resnet18`` (ResNet-18 with GroupNorm).
        pool: how the image encoder ends: ``mean`` (global average; the default)
            or ``spatial_softmax`` (keypoints: keeps where things are).
        crop: random-crop size (training) / centre-crop (inference), as a
            fraction of the camera image side.
        n_obs_steps: observation steps conditioned on (the paper uses 1).
        block_channels: U-Net widths per level.
        blocks_per_level: residual blocks per U-Net level (1 keeps a batch-1
            DDIM-10 query within the CPU latency budget; the paper preset uses 2).
        tacrgb_size: internal (H, W) at which TacRGB is generated; results
            are resized to the sensor's resolution.
        tacrgb_unshuffle: space-to-depth factor before the TacRGB U-Net.
        prediction_type: ``sample`` (the authors' code; the default) or
            ``epsilon`` (the paper's text). On small data ``sample`` learns far
            faster: overfitting 8 force fields for 600 steps, DDIM-10 samples
            correlate 0.999 with their targets with ``sample`` and 0.1-0.3 with
            ``epsilon``.
        force_field_target: what a TacFF model diffuses: ``scaled`` (the field
            over a per-channel scale; the default) or ``residual`` (the field
            minus the training frames' per-cell mean, over a per-channel scale of
            that deviation: a model whose output is 0 predicts the training mean,
            which on a task held in the grasp from the first step, ``pih``, is a
            strong floor).
        tracking_error: also condition on the controller's tracking error,
            ``ee_target_pos - ee_pos`` over its per-axis std (where the data has
            both keys; ``imagination.model.tracking_error``). On ``pih`` the
            press it measures sets the pad's total normal force (4-8 N while the
            peg is pushed on a wall), which the min-max-normalised positions hide:
            without it the model's total normal force was no better than the
            training mean (0.61 against 0.63 N MAE on contact frames), with it
            0.25 N (docs/results.md, section 15).
        num_train_timesteps / num_inference_steps: DDPM steps / DDIM steps.
        sampler_spacing: where the DDIM steps fall (diffusers' ``timestep_spacing``):
            ``leading`` (the default; steps 90, 80, ..., 0 for 10 of 100, so a
            1-step draw runs the denoiser at t = 0 on pure noise) or ``trailing``
            (99, 89, ..., 9: the first step at the last training timestep, where the
            input is pure noise; Lin et al., WACV 2024). A distilled student
            (``imagination.distill``) samples with ``trailing``.
        steps, batch_size, lr, weight_decay, warmup_steps, ema_power,
        mixed_precision (``no`` | ``bf16``), val_every, checkpoint_every,
        val_fraction (held-out episodes), seed.
    extra: free-form notes stored with the model (tacimag does not read them).
    """

    modality: str = "tacff"
    camera: str | None = None
    encoder: str = "small"
    pool: str = "mean"
    crop: float = 0.9
    n_obs_steps: int = 1
    block_channels: tuple[int, ...] = (32, 64)
    blocks_per_level: int = 1
    tacrgb_size: tuple[int, int] = (64, 80)
    tacrgb_unshuffle: int = 4
    prediction_type: str = "sample"
    force_field_target: str = "scaled"
    tracking_error: bool = True
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    sampler_spacing: str = "leading"
    state_embed_dim: int = 64

    steps: int = 5000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 200
    ema_power: float = 0.75
    mixed_precision: str = "no"
    val_every: int = 250
    checkpoint_every: int = 250
    val_fraction: float = 0.1
    seed: int = 0
    extra: dict = field(default_factory=dict)

    @classmethod
    def quick(cls, modality: str = "tacff", **overrides) -> ImaginationConfig:
        base = cls(modality=modality)
        if modality == "tacrgb":
            base = replace(base, block_channels=(32, 64, 128))
        return replace(base, **overrides)

    @classmethod
    def paper(cls, modality: str = "tacff", **overrides) -> ImaginationConfig:
        channels = (64, 128, 256) if modality == "tacrgb" else (64, 128)
        base = cls(
            modality=modality, encoder="resnet18", block_channels=channels, blocks_per_level=2,
            tacrgb_size=(120, 160), tacrgb_unshuffle=4, steps=50000, batch_size=64, lr=1e-4,
            warmup_steps=500, mixed_precision="bf16", val_every=2000, checkpoint_every=2000,
        )
        return replace(base, **overrides)

    @classmethod
    def preset(cls, name: str, modality: str, **overrides) -> ImaginationConfig:
        presets = {"quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name](modality, **overrides)

    def validate(self) -> None:
        """Refuse impossible settings (ValueError, one line) before anything is built."""
        if self.modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {self.modality!r}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError("prediction_type must be 'epsilon' or 'sample'")
        if self.force_field_target not in ("residual", "scaled"):
            raise ValueError(f"force_field_target must be 'residual' or 'scaled', got "
                             f"{self.force_field_target!r}")
        if self.pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {self.pool!r}")
        if not isinstance(self.tracking_error, bool):
            raise ValueError(f"tracking_error must be true or false, got {self.tracking_error!r}")
        if self.n_obs_steps != 1:
            raise ValueError("only n_obs_steps=1 (the paper's setting) is implemented")
        if self.mixed_precision not in ("no", "bf16"):
            raise ValueError("mixed_precision must be 'no' or 'bf16'")
        if self.sampler_spacing not in SAMPLER_SPACINGS:
            raise ValueError(f"sampler_spacing must be one of {SAMPLER_SPACINGS}, got "
                             f"{self.sampler_spacing!r}")
        check_float("crop", self.crop, above=0.0, at_most=1.0)
        check_ints("block_channels", self.block_channels)
        check_int("blocks_per_level", self.blocks_per_level, 1)
        check_ints("tacrgb_size", self.tacrgb_size, length=2)
        check_int("tacrgb_unshuffle", self.tacrgb_unshuffle, 1)
        check_int("state_embed_dim", self.state_embed_dim, 1)
        check_diffusion_fields(self)
        check_training_fields(self)
        h, w = self.tacrgb_size
        if h % self.tacrgb_unshuffle or w % self.tacrgb_unshuffle:
            raise ValueError(f"tacrgb_size {self.tacrgb_size} not divisible by unshuffle")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ImaginationConfig:
        from tacimag.models.checkpoint import config_from_dict

        # saved before the options existed: those models diffused the scaled field,
        # pooled the image by its mean, read no tracking error and sampled "leading"
        data = {"force_field_target": "scaled", "pool": "mean", "tracking_error": False,
                "sampler_spacing": "leading", **data}
        return config_from_dict(cls, data, ("block_channels", "tacrgb_size"))
