"""The touch-informed Diffusion Policy (stage 2 of TacImag).

One encoder per camera and per tactile modality, features concatenated per
observation step and flattened over the observation horizon into the global
conditioning of a temporal 1-D U-Net (FiLM), which denoises a 16-step action
sequence with DDPM (100 steps, noise prediction) at training and DDIM (10
steps) at inference::

    each camera (B, 2, H, W, 3) --crop--> its image encoder --\\
    tactile from the source (B, 2, ...) --> tactile encoder ----+--> (B, 2 * D) global cond
    proprio (B, 2, d) --min-max to [-1, 1]---------------------/
                                                                |
    a_K ~ N(0, I) (B, 16, A) --> [ U-Net1D(a_k, k, cond) -> DDIM step ] x 10 --> actions

Normalisation: actions and proprioception min-max to [-1, 1]; images
[0, 255] -> [-1, 1]; TacFF per channel by the training data's mean and
standard deviation. The tactile encoder depends only on the representation
(TacFF: a small conv net on the 10 x 14 grid; TacRGB: the image encoder), so
real and imagined inputs of one representation meet the same architecture.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from tacimag.data.frames import TARGET_KEY
from tacimag.models.encoders import crop_camera, make_image_encoder, uint8_to_unit
from tacimag.models.frozen import FrozenDenoiser
from tacimag.models.unet1d import ConditionalUNet1D
from tacimag.policy.actions import MIN_RELATIVE_RANGE, MIN_RELATIVE_TURN, relative_poses
from tacimag.policy.config import PolicyConfig
from tacimag.policy.tactile import TactileSource, strip_tactile


@dataclass(frozen=True)
class PolicySpec:
    """What the policy was fitted to: keys, shapes, normalisation statistics."""

    task: str
    camera_keys: tuple[str, ...]
    camera_shapes: tuple[tuple[int, int], ...]  # (H, W) per camera, as in the data
    state_keys: tuple[str, ...]
    state_min: tuple[float, ...]
    state_max: tuple[float, ...]
    action_dim: int
    action_min: tuple[float, ...]
    action_max: tuple[float, ...]
    tactile_modality: str | None
    tactile_shape: tuple[int, ...] | None
    tactile_mean: tuple[float, ...] | None
    tactile_std: tuple[float, ...] | None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PolicySpec:
        data = dict(data)
        if "camera_key" in data:  # saved when a policy read one camera
            data["camera_keys"] = [data.pop("camera_key")]
            data["camera_shapes"] = [data.pop("camera_shape")]
        data["camera_shapes"] = [tuple(shape) for shape in data.get("camera_shapes", ())]
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


class ForceFieldEncoder(nn.Module):
    """(B, 3, 10, 14) normalised TacFF -> (B, out_dim).

    Two convolutions, then ``pool``:

    * ``mean`` (the default): a global average: nearly invariant to where the
      force is, it keeps what a texture or a total says (``sorting``'s dimples
      and weight).
    * ``flatten``: every cell of the (64, 5, 7) map feeds the projection, so the
      encoder keeps *where* on the pad the force is (the field's centroid and
      gradient: how a held part is tilted, which edge meets a rim). It did not
      help on ``pih`` (``PolicyConfig``'s docstring has the figures).
    """

    def __init__(self, out_dim: int = 64, pool: str = "mean",
                 field_shape: tuple[int, int] = (10, 14)):
        super().__init__()
        if pool not in ("flatten", "mean"):
            raise ValueError(f"force-field pool must be flatten or mean, got {pool!r}")
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1), nn.GroupNorm(4, 32), nn.Mish(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GroupNorm(8, 64), nn.Mish(),
        )
        self.pool = pool
        h, w = ((n + 1) // 2 for n in field_shape)  # the stride-2 convolution's output
        self.proj = nn.Linear(64 * h * w if pool == "flatten" else 64, out_dim)
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = self.net(x)
        pooled = features.flatten(1) if self.pool == "flatten" else features.mean(dim=(2, 3))
        return self.proj(pooled)


def resize_camera(camera: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, h, w, 3) uint8: antialiased bilinear, rounded back to grey levels.

    Rounding makes a dataset resized once before training (``train_policy``)
    bit-identical to the same frames resized inside ``encode`` at every query.
    """
    images = camera.permute(0, 3, 1, 2).float()
    images = F.interpolate(images, size=tuple(size), mode="bilinear", align_corners=False,
                           antialias=True)
    return images.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def swap_tactile(tactile: torch.Tensor, fraction: float,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, T, ...) tactile -> the same, with each batch element's replaced, with
    probability ``fraction``, by the element a random permutation of the batch
    maps it to (all T steps together; a permutation may map an element to
    itself). The values stay the dataset's own; only their pairing with the
    cameras and the actions breaks (``PolicyConfig.tactile_swap``).
    """
    b = tactile.shape[0]
    swap = (torch.rand(b, generator=generator) < fraction).to(tactile.device)
    donor = torch.randperm(b, generator=generator).to(tactile.device)
    index = torch.where(swap, donor, torch.arange(b, device=tactile.device))
    return tactile[index]


def _minmax(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    return 2.0 * (x - low) / (high - low) - 1.0


class DiffusionPolicy(nn.Module):
    """pi(actions | camera, tactile, proprio). See the module docstring."""

    def __init__(self, config: PolicyConfig, spec: PolicySpec, tactile: TactileSource):
        super().__init__()
        config.validate()
        if tactile.modality != spec.tactile_modality:
            raise ValueError(f"tactile source gives {tactile.modality}, the policy was built "
                             f"for {spec.tactile_modality}")
        self.config, self.spec = config, spec
        self.tactile = tactile  # a plain attribute: its model is not part of the policy
        if len(spec.camera_shapes) != len(spec.camera_keys):
            raise ValueError(f"spec names {len(spec.camera_keys)} cameras but "
                             f"{len(spec.camera_shapes)} shapes")
        # one encoder per camera, in spec.camera_keys' order (Diffusion Policy's default:
        # cameras that see different things do not share weights)
        self.camera_encoders = nn.ModuleList(
            make_image_encoder(config.encoder, config.pool) for _ in spec.camera_keys)
        self.crops = []
        for shape in spec.camera_shapes:
            h, w = config.image_size or shape
            self.crops.append((max(8, int(round(h * config.crop))),
                               max(8, int(round(w * config.crop)))))
        feature_dim = sum(e.out_dim for e in self.camera_encoders) + len(spec.state_min)
        self.tactile_encoder = None
        if spec.tactile_modality == "tacff":
            self.tactile_encoder = ForceFieldEncoder(pool=config.force_field_pool,
                                                     field_shape=spec.tactile_shape[:2])
        elif spec.tactile_modality == "tacrgb":
            self.tactile_encoder = make_image_encoder(config.encoder, config.pool)
        if self.tactile_encoder is not None:
            feature_dim += self.tactile_encoder.out_dim
        self.unet = ConditionalUNet1D(spec.action_dim, feature_dim * config.n_obs_steps,
                                      down_dims=config.down_dims)
        self.frozen_unet = FrozenDenoiser(self.unet)  # what queries call (models.frozen)

        def buffer(name, values):
            self.register_buffer(name, torch.tensor(values, dtype=torch.float32))

        buffer("state_min", spec.state_min)
        buffer("state_max", spec.state_max)
        buffer("action_min", spec.action_min)
        buffer("action_max", spec.action_max)
        buffer("tactile_mean", spec.tactile_mean or (0.0,))
        buffer("tactile_std", spec.tactile_std or (1.0,))
        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps, beta_schedule="squaredcos_cap_v2",
            clip_sample=True, prediction_type=config.prediction_type,
        )
        self.sampler = DDIMScheduler.from_config(self.noise_scheduler.config,
                                                 set_alpha_to_one=True, steps_offset=0)

    @property
    def observation_keys(self) -> tuple[str, ...]:
        """Keys the policy reads from an observation (the source's tactile key included;
        with relative position actions the commanded position, which the runner turns
        predicted positions into moves from; then what the tactile source needs beside
        them: an imagination's camera and proprioception)."""
        keys = (*self.spec.camera_keys, *self.spec.state_keys, *self.tactile.reads)
        if self.config.position_actions == "relative" and TARGET_KEY not in keys:
            keys += (TARGET_KEY,)
        return keys + tuple(k for k in self.tactile.needs if k not in keys)

    # ------------------------------------------------------------ encoding
    def encode(self, obs: dict, train: bool, generator: torch.Generator | None = None,
               return_tactile: bool = False):
        """obs: (B, T_obs, ...) tensors -> global conditioning (B, T_obs * D).

        With ``return_tactile`` also the tactile input the source gave (B, T_obs, ...).
        """
        device = self.state_min.device
        obs = {k: v.to(device) for k, v in strip_tactile(obs, self.tactile.reads).items()}
        b, t = obs[self.spec.camera_keys[0]].shape[:2]
        features = []
        for key, encoder, crop in zip(self.spec.camera_keys, self.camera_encoders, self.crops):
            camera = obs[key].reshape(b * t, *obs[key].shape[2:])
            if self.config.image_size and tuple(camera.shape[1:3]) != tuple(self.config.image_size):
                camera = resize_camera(camera, self.config.image_size)
            images = crop_camera(camera, crop, train=train, generator=generator)
            features.append(encoder(images))
        given = self.tactile(obs, generator)
        if given is not None:
            if train and self.config.tactile_swap > 0:
                given = swap_tactile(given, self.config.tactile_swap, generator)
            tactile = given.reshape(b * t, *given.shape[2:])
            if self.spec.tactile_modality == "tacff":
                x = (tactile.float() - self.tactile_mean) / self.tactile_std
                if self.config.force_field_input == "asinh":
                    # the field is heavy-tailed (a pressed taxel reaches hundreds of
                    # standard deviations): asinh is linear near zero, logarithmic
                    # beyond, so one hard press no longer drowns the pattern
                    x = torch.asinh(x)
                features.append(self.tactile_encoder(x.permute(0, 3, 1, 2)))
            else:
                x = uint8_to_unit(tactile)
                x = F.interpolate(x, size=self.config.tactile_image_size, mode="bilinear",
                                  align_corners=False, antialias=True)
                features.append(self.tactile_encoder(x))
        state = torch.cat([obs[k].reshape(b * t, -1).float() for k in self.spec.state_keys], -1)
        features.append(_minmax(state, self.state_min, self.state_max).clamp(-1.5, 1.5))
        cond = torch.cat(features, dim=-1).reshape(b, -1)
        return (cond, given) if return_tactile else cond

    # ------------------------------------------------------------ training
    def compute_loss(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """batch: observation keys (B, T_obs, ...) and ``action`` (B, horizon, A)."""
        cond = self.encode(batch, train=True, generator=generator)
        device = cond.device
        actions = self._relative(batch["action"].to(device).float(), batch, sign=-1.0)
        actions = _minmax(actions, self.action_min, self.action_max)
        noise = torch.randn(actions.shape, generator=generator).to(device)
        steps = torch.randint(0, self.config.num_train_timesteps, (len(actions),),
                              generator=generator).to(device)
        noisy = self.noise_scheduler.add_noise(actions, noise, steps)
        target = noise if self.config.prediction_type == "epsilon" else actions
        return F.mse_loss(self.unet(noisy, steps, cond).float(), target)

    def _relative(self, actions: torch.Tensor, obs: dict, sign: float) -> torch.Tensor:
        """``policy.actions.relative_poses`` with this policy's settings."""
        return relative_poses(actions, obs, self.config.position_actions,
                              self.config.rotation_actions, sign)

    # ------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_actions(self, obs: dict, generator: torch.Generator | None = None,
                        num_steps: int | None = None, return_tactile: bool = False):
        """obs (B, T_obs, ...) -> the whole predicted sequence (B, horizon, A), env units
        (with ``position_actions="relative"``, x, y, z are commanded positions in m).

        With ``return_tactile`` also the tactile input the policy saw (or None).
        """
        cond, tactile = self.encode(obs, train=False, generator=generator, return_tactile=True)
        self.sampler.set_timesteps(num_steps or self.config.num_inference_steps)
        x = torch.randn((len(cond), self.config.horizon, self.spec.action_dim),
                        generator=generator).to(cond.device)
        for k in self.sampler.timesteps:
            x = self.sampler.step(self.frozen_unet(x, k, cond), k, x).prev_sample
        span = self.action_max - self.action_min
        actions = self._relative((x + 1.0) / 2.0 * span + self.action_min, obs, sign=1.0).cpu()
        if tactile is not None:
            tactile = tactile.cpu()
        return (actions, tactile) if return_tactile else actions


# The narrowest range min-max normalisation may stretch to [-1, 1], per key and
# in that key's unit. A dimension the expert barely moves (the upright-keeping
# rotation, +-0.003 action units; the quaternion, +-1e-3) would otherwise turn
# its noise into full-scale inputs and targets.
MIN_ACTION_RANGE = 0.2  # action units (the env's actions lie in [-1, 1])
MIN_STATE_RANGE = {"ee_pos": 0.01, "ee_quat": 0.2, "ee_target_pos": 0.01,
                   "gripper": 0.002}  # m, unit quaternion, m, m


def widened_range(low: np.ndarray, high: np.ndarray, min_range: np.ndarray | float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) widened symmetrically about their centre to at least ``min_range``."""
    centre, half = (low + high) / 2.0, np.maximum((high - low) / 2.0, np.asarray(min_range) / 2.0)
    return centre - half, centre + half


def fit_policy_spec(task: str, camera_keys: tuple[str, ...], state_keys: tuple[str, ...],
                    frames: dict[str, np.ndarray], modality: str | None,
                    tactile: np.ndarray | None, actions: np.ndarray | None = None,
                    relative_positions: bool = False,
                    relative_turns: bool = False) -> PolicySpec:
    """Normalisation statistics from the training frames.

    ``actions`` (M, A): the values the policy learns to predict, where they are not
    the frames' ``action`` (relative commanded positions: every (query, horizon
    step) pair); with ``relative_positions`` their x, y, z are metres, with
    ``relative_turns`` their rotation dimensions radians.
    """
    state = np.concatenate([frames[k].reshape(len(frames[k]), -1) for k in state_keys], 1)
    actions = frames["action"] if actions is None else actions
    action_floor = np.full(actions.shape[1], MIN_ACTION_RANGE)
    if relative_positions:
        action_floor[:3] = MIN_RELATIVE_RANGE
    if relative_turns:
        action_floor[3:6] = MIN_RELATIVE_TURN
    a_min, a_max = widened_range(actions.min(axis=0), actions.max(axis=0), action_floor)
    state_floor = np.concatenate([
        np.full(frames[k].reshape(len(frames[k]), -1).shape[1], MIN_STATE_RANGE.get(k, 1e-6))
        for k in state_keys])
    s_min, s_max = widened_range(state.min(axis=0), state.max(axis=0), state_floor)
    mean = std = shape = None
    if modality is not None:
        shape = tuple(int(v) for v in tactile.shape[1:])
        if modality == "tacff":
            flat_t = tactile.reshape(-1, tactile.shape[-1])
            mean = tuple(float(v) for v in flat_t.mean(0))
            std = tuple(float(v) for v in np.maximum(flat_t.std(0), 1e-6))
    return PolicySpec(
        task=task, camera_keys=tuple(camera_keys),
        camera_shapes=tuple(tuple(int(v) for v in frames[key].shape[1:3]) for key in camera_keys),
        state_keys=tuple(state_keys), state_min=tuple(map(float, s_min)),
        state_max=tuple(map(float, s_max)), action_dim=int(actions.shape[1]),
        action_min=tuple(map(float, a_min)), action_max=tuple(map(float, a_max)),
        tactile_modality=modality, tactile_shape=shape, tactile_mean=mean, tactile_std=std,
    )
