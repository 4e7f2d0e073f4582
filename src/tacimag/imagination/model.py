"""G_phi: the tactile imagination model (stage 1 of TacImag).

A conditional DDPM that generates the tactile observation a GelSight-style
sensor would produce, from one camera image and the proprioception of the same
time step (the paper's setting, one observation step)::

    camera image (H x W x 3, uint8) --crop--> image encoder ----------\\
                                                                        +--> cond (B, D)
    proprio (ee_pos ++ ee_quat (++ ee_target_pos) (++ gripper)) --min-max--\\
    tracking error (ee_target_pos - ee_pos) --over its std--------------+-> MLP
                                                                        |
    x_K ~ N(0, I) --> [ U-Net(x_k, k, cond) -> DDIM step ] x 10 --> x_0 --> un-normalise
                                                                        |
                      TacFF: (B, 10, 14, 3) float32 newtons  <----------+
                      TacRGB: (B, H, W, 3) uint8 (sensor resolution)

Targets are diffused in a normalised form: TacFF divided per channel by a
robust maximum of the training data (so values lie in [-1, 1]); TacRGB as its
deviation from the sensor's background frame, in [-1, 1] units of a robust
maximum deviation, at ``tacrgb_size`` (internal) resolution. Schedulers are
diffusers' ``DDPMScheduler`` (100 steps, squaredcos_cap_v2) for training and
``DDIMScheduler`` for sampling. ``imagine(obs, samples=K)`` draws K samples per
frame in one batch and returns their mean, spread and (TacFF) contact
probability (:class:`ImaginedSamples`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from tacimag.data.frames import state_vector
from tacimag.imagination.config import DATASET_KEY, ImaginationConfig
from tacimag.imagination.metrics import DEFAULT_CONTACT_NORMAL_N, contact_probability
from tacimag.models.encoders import crop_camera, make_image_encoder
from tacimag.models.frozen import FrozenDenoiser
from tacimag.models.unet2d import ConditionalUNet2D
from tacimag.models.validation import check_int


@dataclass(frozen=True)
class ImaginationSpec:
    """What the model was fitted to: keys, shapes and normalisation statistics."""

    task: str
    modality: str
    camera_key: str
    camera_shape: tuple[int, int]  # H, W of the camera images
    state_keys: tuple[str, ...]
    state_min: tuple[float, ...]
    state_max: tuple[float, ...]
    tactile_shape: tuple[int, int, int]  # the dataset's per-step tactile shape
    tactile_scale: tuple[float, ...]  # TacFF: per channel (N); TacRGB: one value (0..255 units)
    # per-axis std (m) of the controller's tracking error over the training frames; None:
    # the model does not read it (config off, no ee_target_pos, or saved before it existed)
    tracking_error_scale: tuple[float, float, float] | None = None

    @property
    def state_dim(self) -> int:
        return len(self.state_min)

    @property
    def target_key(self) -> str:
        return DATASET_KEY[self.modality]

    @property
    def conditioning_state_dim(self) -> int:
        """Width of the state the MLP reads: the state keys, plus 3 with the tracking error."""
        return self.state_dim + (0 if self.tracking_error_scale is None else 3)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ImaginationSpec:
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


TRACKING_KEYS = ("ee_target_pos", "ee_pos")  # tracking error = the first minus the second


def tracking_error(frames: dict):
    """(N, 3) m: the commanded TCP position minus the measured one, from numpy
    arrays or torch tensors (returned as the same kind).

    Under the simulator's (and most arms') impedance control, this offset is what
    pushes on a contact: a TCP held back by the rim while its target runs ahead
    is pressing. Its few millimetres vanish beside the workspace-wide range that
    min-max normalises ``ee_pos`` and ``ee_target_pos`` by, so the model reads it
    as a feature of its own.
    """
    target, measured = (frames[k] for k in TRACKING_KEYS)
    return (target - measured).reshape(len(target), 3)


def conditioning_state(frames: dict, state_keys: tuple[str, ...], with_tracking_error: bool
                       ) -> np.ndarray:
    """(N, D) float32, un-normalised: the state keys as :func:`state_vector`, then
    (``with_tracking_error``) the tracking error.

    What a model conditions on besides the camera (``with_tracking_error`` when
    its spec has a ``tracking_error_scale``); the nearest-neighbour baseline reads
    the same.
    """
    state = state_vector(frames, state_keys)
    if not with_tracking_error:
        return state
    return np.concatenate([state, tracking_error(frames)], axis=1).astype(np.float32)


def fit_spec(task: str, modality: str, camera_key: str, state_keys: tuple[str, ...],
             frames: dict[str, np.ndarray], state: np.ndarray, background: np.ndarray | None,
             with_tracking_error: bool = False) -> ImaginationSpec:
    """Normalisation statistics from the training frames.

    ``with_tracking_error``: the model also reads ``ee_target_pos - ee_pos``
    (:func:`tracking_error`), scaled by its per-axis std over ``frames``; ignored
    where ``state_keys`` lack either key.
    """
    target = frames[DATASET_KEY[modality]]
    if modality == "tacff":
        # background: None, or the per-cell mean field (rows, cols, 3) of a residual target
        field = target if background is None else target - background[None]
        scale = np.percentile(np.abs(field).reshape(-1, target.shape[-1]), 99.9, axis=0)
    else:
        deviation = np.abs(target.astype(np.float32) - background.astype(np.float32))
        scale = np.array([np.percentile(deviation, 99.9)])
    scale = np.maximum(scale, 1e-6 if modality == "tacff" else 1.0)
    tracking_scale = None
    if with_tracking_error and all(k in state_keys for k in TRACKING_KEYS):
        # floor: 0.1 mm, so that a store whose target never leaves the TCP does not blow up
        error = np.asarray(tracking_error(frames), dtype=np.float32)
        tracking_scale = tuple(float(v) for v in np.maximum(error.std(0), 1e-4))
    return ImaginationSpec(
        task=task, modality=modality, camera_key=camera_key,
        camera_shape=tuple(int(v) for v in frames[camera_key].shape[1:3]),
        state_keys=tuple(state_keys),
        state_min=tuple(float(v) for v in state.min(axis=0)),
        state_max=tuple(float(v) for v in state.max(axis=0)),
        tactile_shape=tuple(int(v) for v in target.shape[1:]),
        tactile_scale=tuple(float(v) for v in scale),
        tracking_error_scale=tracking_scale,
    )


@dataclass(frozen=True)
class ImaginedSamples:
    """K imagined samples of each of B frames, and their summary (``imagine(samples=K)``).

    Attributes:
        samples: (B, K, *tactile_shape) in the dataset's dtype and units (TacFF
            float32 newtons, TacRGB uint8); the K samples of a frame differ by
            their initial noise only.
        mean: (B, *tactile_shape) float32, the per-cell (per-pixel) mean over the K
            samples, in dataset units (TacRGB: 0..255, before rounding).
        spread: (B, *tactile_shape) float32, the per-cell standard deviation over
            the K samples (population, ddof 0), same units.
        contact_probability: (B,) float32 for TacFF: the fraction of the K samples
            whose total normal force (normal channel summed over the cells) is
            above ``contact_threshold_n``; None for TacRGB.
        contact_threshold_n: that threshold, newtons.
    """

    samples: np.ndarray
    mean: np.ndarray
    spread: np.ndarray
    contact_probability: np.ndarray | None
    contact_threshold_n: float

    @property
    def frame_spread(self) -> np.ndarray:
        """(B,) float32: the spread averaged over a frame's cells and channels."""
        return self.spread.reshape(len(self.spread), -1).mean(axis=1)


def make_schedulers(config: ImaginationConfig) -> tuple[DDPMScheduler, DDIMScheduler]:
    ddpm = DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps, beta_schedule="squaredcos_cap_v2",
        clip_sample=True, prediction_type=config.prediction_type,
    )
    ddim = DDIMScheduler.from_config(ddpm.config, set_alpha_to_one=True, steps_offset=0,
                                     timestep_spacing=config.sampler_spacing)
    return ddpm, ddim


class TactileImagination(nn.Module):
    """G_phi(camera image, proprio) -> tactile observation. See the module docstring."""

    def __init__(self, config: ImaginationConfig, spec: ImaginationSpec,
                 background: np.ndarray | None = None):
        super().__init__()
        config.validate()
        self.config, self.spec = config, spec
        self.encoder = make_image_encoder(config.encoder, config.pool)
        self.state_mlp = nn.Sequential(
            nn.Linear(spec.conditioning_state_dim, config.state_embed_dim), nn.Mish(),
            nn.Linear(config.state_embed_dim, config.state_embed_dim),
        )
        cond_dim = self.encoder.out_dim + config.state_embed_dim
        h, w = spec.camera_shape
        self.crop = (max(8, int(round(h * config.crop))), max(8, int(round(w * config.crop))))
        if spec.modality == "tacff":
            rows, cols, channels = spec.tactile_shape
            self.target_chw = (channels, rows, cols)
            self.denoiser = ConditionalUNet2D(channels, rows, cols, cond_dim, config.block_channels,
                                              blocks_per_level=config.blocks_per_level)
        else:
            ih, iw = config.tacrgb_size
            self.target_chw = (3, ih, iw)
            self.denoiser = ConditionalUNet2D(
                3, ih, iw, cond_dim, config.block_channels, unshuffle=config.tacrgb_unshuffle,
                blocks_per_level=config.blocks_per_level,
            )
        self.frozen_denoiser = FrozenDenoiser(self.denoiser)  # what sampling calls (models.frozen)
        self.register_buffer("state_min", torch.tensor(spec.state_min, dtype=torch.float32))
        self.register_buffer("state_max", torch.tensor(spec.state_max, dtype=torch.float32))
        self.register_buffer("tactile_scale", torch.tensor(spec.tactile_scale, dtype=torch.float32))
        if spec.tracking_error_scale is not None:
            self.register_buffer("tracking_error_scale",
                                 torch.tensor(spec.tracking_error_scale, dtype=torch.float32))
        bg = torch.zeros(self.target_chw)
        if spec.modality == "tacff" and background is not None:
            # a residual target: the training frames' per-cell mean field, (rows, cols, 3) N
            bg = torch.from_numpy(np.asarray(background, np.float32)).permute(2, 0, 1)
        elif spec.modality == "tacrgb":
            if background is None:
                raise ValueError("a TacRGB model needs the sensor's background frame")
            frame = torch.from_numpy(np.asarray(background)).permute(2, 0, 1)[None].float()
            bg = self._resize(frame, self.target_chw[1:])[0]
        # TacRGB: (3, h, w) in 0..255 units; TacFF: (3, rows, cols) N, zero unless residual
        self.register_buffer("background", bg)
        self.noise_scheduler, self.sampler = make_schedulers(config)

    # ------------------------------------------------------------ normalisation
    @staticmethod
    def _resize(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        if tuple(images.shape[-2:]) == tuple(size):
            return images
        return F.interpolate(images, size=tuple(size), mode="bilinear", align_corners=False,
                             antialias=True)

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        """(B, conditioning_state_dim) as :func:`conditioning_state` -> the MLP's input:
        the state keys min-max to [-1, 1], the tracking error over its std."""
        d = self.spec.state_dim
        span = (self.state_max - self.state_min).clamp_min(1e-6)
        out = (2.0 * (state[:, :d] - self.state_min) / span - 1.0).clamp(-1.5, 1.5)
        if self.spec.tracking_error_scale is None:
            return out
        # clamped far out: a policy's wound-up target (up to 20 mm) must not swamp the MLP
        error = (state[:, d:] / self.tracking_error_scale).clamp(-10.0, 10.0)
        return torch.cat([out, error], dim=-1)

    def normalize_target(self, tactile: torch.Tensor) -> torch.Tensor:
        """Dataset tactile (B, *tactile_shape) -> diffused target (B, C, h, w)."""
        x = tactile.float().permute(0, 3, 1, 2)
        if self.spec.modality == "tacff":
            return (x - self.background) / self.tactile_scale[None, :, None, None]
        x = self._resize(x, self.target_chw[1:])
        return ((x - self.background) / self.tactile_scale).clamp(-1.0, 1.0)

    def unnormalize_target(self, x: torch.Tensor) -> torch.Tensor:
        """Diffused target (B, C, h, w) -> dataset layout (B, *tactile_shape), float."""
        if self.spec.modality == "tacff":
            return (x * self.tactile_scale[None, :, None, None] + self.background
                    ).permute(0, 2, 3, 1)
        image = x * self.tactile_scale + self.background
        image = self._resize(image, self.spec.tactile_shape[:2])
        return image.clamp(0.0, 255.0).permute(0, 2, 3, 1)

    # ------------------------------------------------------------ conditioning
    def condition(self, obs: dict[str, torch.Tensor], train: bool = False,
                  generator: torch.Generator | None = None) -> torch.Tensor:
        """obs: camera (B, H, W, 3) uint8 and the state keys -> cond (B, D)."""
        images = crop_camera(obs[self.spec.camera_key].to(self.state_min.device), self.crop,
                             train=train, generator=generator)
        parts = [obs[k].reshape(len(images), -1).float() for k in self.spec.state_keys]
        if self.spec.tracking_error_scale is not None:
            parts.append(tracking_error(obs).float())
        state = torch.cat(parts, dim=-1).to(images.device)
        return torch.cat([self.encoder(images), self.state_mlp(self.normalize_state(state))], -1)

    # ------------------------------------------------------------ training
    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
                     ) -> torch.Tensor:
        """Denoising loss on a batch holding the camera, state keys and the tactile target."""
        cond = self.condition(batch, train=True, generator=generator)
        x0 = self.normalize_target(batch[self.spec.target_key].to(cond.device))
        noise = torch.randn(x0.shape, generator=generator).to(x0.device)
        steps = torch.randint(0, self.config.num_train_timesteps, (len(x0),),
                              generator=generator).to(x0.device)
        noisy = self.noise_scheduler.add_noise(x0, noise, steps)
        prediction = self.denoiser(noisy, steps, cond)
        target = noise if self.config.prediction_type == "epsilon" else x0
        return F.mse_loss(prediction.float(), target)

    # ------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, cond: torch.Tensor, num_steps: int | None = None,
               generator: torch.Generator | None = None, return_sequence: bool = False):
        """DDIM from noise to a normalised target (B, C, h, w).

        ``num_steps``: DDIM steps, 1..num_train_timesteps (None: the config's
        ``num_inference_steps``). With ``return_sequence`` also returns
        [(k, x_0 estimate at step k)], starting with the initial noise at
        k = num_train_timesteps.
        """
        noise = torch.randn((len(cond), *self.target_chw), generator=generator).to(cond.device)
        return self.denoise(cond, noise, num_steps, return_sequence)

    def denoise(self, cond: torch.Tensor, noise: torch.Tensor, num_steps: int | None = None,
                return_sequence: bool = False):
        """DDIM (eta = 0, deterministic) from the given initial noise (B, C, h, w).

        :meth:`sample` with the noise drawn by the caller, and with gradients where
        the caller enables them: distillation (``imagination.distill``) trains a
        student through its one or two steps from the noise its teacher starts from.
        """
        steps = self.config.num_inference_steps if num_steps is None else num_steps
        check_num_steps(steps, self.config.num_train_timesteps)
        self.sampler.set_timesteps(steps)
        x = noise
        sequence = [(self.config.num_train_timesteps, x.detach().clone())]
        for t in self.sampler.timesteps:
            out = self.frozen_denoiser(x, t, cond)
            result = self.sampler.step(out, t, x)
            x = result.prev_sample
            if return_sequence:
                sequence.append((int(t), result.pred_original_sample.detach().clamp(-1, 1)))
        return (x, sequence) if return_sequence else x

    @torch.no_grad()
    def imagine(self, obs_batch: dict, num_steps: int | None = None,
                generator: torch.Generator | None = None, samples: int | None = None,
                contact_threshold_n: float = DEFAULT_CONTACT_NORMAL_N
                ) -> np.ndarray | ImaginedSamples:
        """Imagined tactile observations with the dataset's shape, dtype and units.

        Args:
            obs_batch: the camera key (B, H, W, 3) uint8 and the state keys
                (B, d), numpy or torch.
            num_steps: DDIM steps (default ``config.num_inference_steps``, 10).
            generator: a ``torch.Generator`` for the initial noise (DDIM with
                eta = 0 is otherwise deterministic).
            samples: None for one sample per frame; K >= 1 to draw K samples of
                every frame in one batch of B x K (the camera and proprio are
                encoded once per frame) and summarise them.
            contact_threshold_n: with ``samples``, the total normal force (N) above
                which a TacFF sample is in contact (the fidelity metrics' rule).
        Returns:
            Without ``samples``: TacFF (B, 10, 14, 3) float32 newtons, or TacRGB
            (B, H, W, 3) uint8. With ``samples=K``: :class:`ImaginedSamples`
            (samples (B, K, ...), mean, spread, contact probability). The noise is
            drawn frame-major (frame 0's K samples, then frame 1's...), so
            ``samples=1`` gives the same fields as ``samples=None``.
        """
        k = 1 if samples is None else samples
        check_int("samples", k, 1)
        obs = {key: torch.as_tensor(np.asarray(obs_batch[key])) for key in self.required_keys}
        # a model loaded for inference is already in eval mode; switching every
        # submodule twice per call costs ~0.6 ms of a one-step imagination's ~10
        was_training = self.training
        if was_training:
            self.eval()
        try:
            cond = self.condition(obs)
            if k > 1:
                cond = cond.repeat_interleave(k, dim=0)
            x = self.sample(cond, num_steps, generator)
            out = self.unnormalize_target(x).cpu().numpy().astype(np.float32)
        finally:
            if was_training:
                self.train()
        if samples is None:
            return self._dataset_dtype(out)
        out = out.reshape(-1, k, *out.shape[1:])
        probability = None
        if self.spec.modality == "tacff":
            probability = contact_probability(out, contact_threshold_n).astype(np.float32)
        return ImaginedSamples(samples=self._dataset_dtype(out), mean=out.mean(axis=1),
                               spread=out.std(axis=1), contact_probability=probability,
                               contact_threshold_n=float(contact_threshold_n))

    def _dataset_dtype(self, x: np.ndarray) -> np.ndarray:
        """Float tactile in dataset units -> the dataset's dtype (TacRGB: rounded uint8)."""
        if self.spec.modality == "tacrgb":
            return np.round(x).astype(np.uint8)
        return x.astype(np.float32)

    @torch.no_grad()
    def imagine_dataset(self, frames: dict[str, np.ndarray], samples: int = 1, seed: int = 0,
                        num_steps: int | None = None, batch_size: int = 256,
                        progress=None, summary: bool = False,
                        contact_threshold_n: float = DEFAULT_CONTACT_NORMAL_N
                        ) -> np.ndarray | ImaginedSamples:
        """Imagine every frame of a dataset ``samples`` times, in large batches.

        frames: the required keys as (N, ...) arrays. Returns (N, samples,
        *tactile_shape) in dataset units; the samples of a frame differ by their
        initial noise. ``batch_size`` frames (x ``samples``) go through
        :meth:`imagine` at a time; ``progress(n)`` is called per batch. With
        ``summary`` returns the :class:`ImaginedSamples` of all N frames instead
        (contact probability with ``contact_threshold_n``).
        """
        check_int("samples", samples, 1)
        check_int("batch_size", batch_size, 1)
        keys = self.required_keys
        n = len(frames[keys[0]])
        if n == 0:
            raise ValueError("no frames to imagine")
        generator = torch.Generator().manual_seed(seed)
        out: dict[str, np.ndarray] = {}  # preallocated on the first batch: datasets are large
        for start in range(0, n, batch_size):
            rows = slice(start, min(n, start + batch_size))
            part = self.imagine({k: frames[k][rows] for k in keys}, num_steps, generator,
                                samples=samples, contact_threshold_n=contact_threshold_n)
            fields = {"samples": part.samples}
            if summary:
                fields.update(mean=part.mean, spread=part.spread)
                if part.contact_probability is not None:
                    fields["contact_probability"] = part.contact_probability
            for name, value in fields.items():
                if name not in out:
                    out[name] = np.empty((n, *value.shape[1:]), value.dtype)
                out[name][rows] = value
            if progress is not None:
                progress(rows.stop - rows.start)
        if not summary:
            return out["samples"]
        return ImaginedSamples(samples=out["samples"], mean=out["mean"], spread=out["spread"],
                               contact_probability=out.get("contact_probability"),
                               contact_threshold_n=float(contact_threshold_n))

    @property
    def required_keys(self) -> tuple[str, ...]:
        return (self.spec.camera_key, *self.spec.state_keys)


def check_num_steps(num_steps, num_train_timesteps: int) -> None:
    """DDIM steps must be an integer in 1..num_train_timesteps (ValueError, one line)."""
    check_int("num_steps (DDIM denoising steps)", num_steps, 1, num_train_timesteps)
