"""``tacimag bench policy``: stage-2 training step time and policy query latency.

Built with the simulator presets' shapes and random inputs (no dataset needed).
The training step is timed as training runs it: on camera frames already
resized to the preset's ``image_size`` (``train_policy`` resizes a dataset
once) and, for ``*_imag``, on imagined tactile precomputed over the dataset
(``imagination_samples`` per frame), with that one-off cost reported per frame
beside it; with ``imagination_samples=0``
the frozen model runs inside every step, as the paper's code does.
A *query* is what a robot pays every ``n_action_steps`` control steps: imagine
the tactile of the 2 observation steps (``*_imag``), encode, and denoise the
16-step action sequence — 10 DDIM steps (ours, the paper's setting) or 100
DDPM steps (what the paper authors' code runs).
"""

from __future__ import annotations

import copy

import torch
from diffusers import DDPMScheduler

from tacimag.imagination.bench import _synthetic as synthetic_imagination
from tacimag.models.training import make_optimizer
from tacimag.policy.config import TACTILE_CONFIGS, PolicyConfig
from tacimag.policy.model import DiffusionPolicy, PolicySpec, resize_camera
from tacimag.policy.tactile import (
    IMAGINED_KEY,
    ImaginedTactile,
    PrecomputedImagination,
    RealTactile,
    TactileSource,
)
from tacimag.timing import median_seconds

CAMERA = {"quick": 96, "paper": 256}
TACTILE_RGB = {"quick": (120, 160), "paper": (240, 320)}


def _policy(tactile: str, preset: str) -> DiffusionPolicy:
    config = PolicyConfig.preset(preset, tactile)
    modality, source_kind = TACTILE_CONFIGS[tactile]
    shape = None
    if modality == "tacff":
        shape = (10, 14, 3)
    elif modality == "tacrgb":
        shape = (*TACTILE_RGB[preset], 3)
    cam = CAMERA[preset]
    spec = PolicySpec(
        task="bench", camera_key="rgb_wrist", camera_shape=(cam, cam),
        state_keys=("ee_pos", "ee_quat"), state_min=(-1.0,) * 7, state_max=(1.0,) * 7,
        action_dim=6, action_min=(-1.0,) * 6, action_max=(1.0,) * 6,
        tactile_modality=modality, tactile_shape=shape,
        tactile_mean=(0.0,) * 3 if modality == "tacff" else None,
        tactile_std=(1.0,) * 3 if modality == "tacff" else None,
    )
    if source_kind == "none":
        source = TactileSource()
    elif source_kind == "real":
        source = RealTactile(modality)
    else:
        source = ImaginedTactile(synthetic_imagination(modality, preset)[0])
    return DiffusionPolicy(config, spec, source)


def _obs(policy: DiffusionPolicy, batch: int, preset: str) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    t = policy.config.n_obs_steps
    cam = CAMERA[preset]
    obs = {"rgb_wrist": torch.randint(0, 255, (batch, t, cam, cam, 3), generator=g,
                                      dtype=torch.uint8),
           "ee_pos": torch.rand(batch, t, 3, generator=g),
           "ee_quat": torch.rand(batch, t, 4, generator=g),
           "action": torch.rand(batch, policy.config.horizon, 6, generator=g) * 2 - 1}
    if policy.spec.tactile_modality == "tacff":
        obs["tactile_ff"] = torch.randn(batch, t, 10, 14, 3, generator=g)
    elif policy.spec.tactile_modality == "tacrgb":
        obs["tactile_rgb"] = torch.randint(0, 255, (batch, t, *TACTILE_RGB[preset], 3),
                                           generator=g, dtype=torch.uint8)
    return obs


def _precomputed(policy: DiffusionPolicy, batch: dict, preset: str) -> tuple[DiffusionPolicy, dict,
                                                                           float]:
    """The training-time twin of an imagined policy, its batch, and the
    precomputation's cost per dataset frame (ms)."""
    online = policy.tactile
    samples = policy.config.imagination_samples
    frames = {k: v[:, -1].numpy() for k, v in batch.items() if k in online.model.required_keys}
    seconds = median_seconds(lambda: online.imagine_frames(frames, samples, seed=0), 1)
    imagined = online.imagine_frames(frames, samples, seed=0)  # (B, K, ...) one per element
    trained = copy.copy(policy)
    trained.tactile = PrecomputedImagination(online.modality)
    t = policy.config.n_obs_steps
    batch = {**batch, IMAGINED_KEY: torch.as_tensor(imagined)[:, None].expand(
        -1, t, *imagined.shape[1:]).contiguous()}
    return trained, batch, 1e3 * seconds / len(frames[online.model.required_keys[0]])


def bench_one(tactile: str, preset: str = "quick", train_repeats: int = 3,
              query_repeats: int = 10) -> dict:
    policy = _policy(tactile, preset)
    batch = _obs(policy, policy.config.batch_size, preset)
    trained, precompute_ms = policy, None
    if isinstance(policy.tactile, ImaginedTactile) and policy.config.imagination_samples > 0:
        trained, batch, precompute_ms = _precomputed(policy, batch, preset)
    size = policy.config.image_size
    if size:  # train_policy resizes the dataset's camera once, before training
        camera = batch["rgb_wrist"]
        batch = {**batch, "rgb_wrist": resize_camera(camera.flatten(0, 1), size).reshape(
            *camera.shape[:2], *size, 3)}
    optimizer = make_optimizer([p for p in policy.parameters() if p.requires_grad], 1e-4)

    def train_step():
        trained.train()
        loss = trained.compute_loss(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    row = {"preset": preset, "tactile": tactile, "batch_size": policy.config.batch_size,
           "params_m": sum(p.numel() for p in policy.parameters()) / 1e6,
           "torch_threads": torch.get_num_threads()}
    row["train_step_ms"] = 1e3 * median_seconds(train_step, train_repeats)
    row["precompute_ms_per_frame"] = precompute_ms
    policy.eval()
    one = {k: v[:1] for k, v in _obs(policy, 1, preset).items() if k != "action"}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 queries: one thread avoids synchronisation overhead
    try:
        row["query_ms_ddim10"] = 1e3 * median_seconds(lambda: policy.predict_actions(one),
                                                 query_repeats)
        ddpm_policy = copy.copy(policy)
        ddpm_policy.sampler = DDPMScheduler.from_config(policy.noise_scheduler.config)
        row["query_ms_ddpm100"] = 1e3 * median_seconds(
            lambda: ddpm_policy.predict_actions(one, num_steps=100), max(3, query_repeats // 3))
    finally:
        torch.set_num_threads(threads)
    return row


def bench_policy(tactiles=tuple(TACTILE_CONFIGS), presets=("quick",)) -> list[dict]:
    return [bench_one(t, p) for p in presets for t in tactiles]


def format_bench_policy(rows: list[dict]) -> str:
    lines = [f"{'preset':<7}{'tactile':<10}{'params(M)':>10}{'train step':>12}"
             f"{'imagine/frame':>15}{'query DDIM10':>14}{'query DDPM100':>15}   (ms; train "
             f"batch {rows[0]['batch_size']}; imagine/frame: the one-off precomputation of "
             "*_imag; queries at batch 1, 1 thread)"]
    for r in rows:
        pre = r.get("precompute_ms_per_frame")
        lines.append(f"{r['preset']:<7}{r['tactile']:<10}{r['params_m']:>10.2f}"
                     f"{r['train_step_ms']:>12.0f}{'-' if pre is None else f'{pre:.1f}':>15}"
                     f"{r['query_ms_ddim10']:>14.1f}{r['query_ms_ddpm100']:>15.1f}")
    return "\n".join(lines)
