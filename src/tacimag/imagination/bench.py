"""``tacimag bench imagination``: stage-1 training step time and DDIM latency.

Models are built with the shapes of the simulator's presets (quick: 96 px
camera, 120 x 160 TacRGB; paper: 256 px camera, 240 x 320 TacRGB) and random
inputs, so no dataset is needed. Latency = one ``imagine`` call (encoder, then
DDIM with ``num_inference_steps`` denoiser calls, un-normalisation).
"""

from __future__ import annotations

import numpy as np
import torch

from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.model import ImaginationSpec, TactileImagination
from tacimag.models.training import make_optimizer
from tacimag.timing import median_seconds

SHAPES = {"quick": {"camera": 96, "tactile": (120, 160)},
          "paper": {"camera": 256, "tactile": (240, 320)}}


def _synthetic(modality: str, preset: str):
    shapes = SHAPES[preset]
    cam = shapes["camera"]
    tactile = (10, 14, 3) if modality == "tacff" else (*shapes["tactile"], 3)
    spec = ImaginationSpec(
        task="bench", modality=modality, camera_key="rgb_wrist", camera_shape=(cam, cam),
        state_keys=("ee_pos", "ee_quat"), state_min=(-1.0,) * 7, state_max=(1.0,) * 7,
        tactile_shape=tactile, tactile_scale=(1.0,) * (3 if modality == "tacff" else 1),
    )
    background = np.full((*shapes["tactile"], 3), 120, np.uint8) if modality == "tacrgb" else None
    config = ImaginationConfig.preset(preset, modality)
    return TactileImagination(config, spec, background), spec


def _batch(spec: ImaginationSpec, n: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    cam = spec.camera_shape[0]
    batch = {
        "rgb_wrist": torch.randint(0, 255, (n, cam, cam, 3), generator=g, dtype=torch.uint8),
        "ee_pos": torch.rand(n, 3, generator=g), "ee_quat": torch.rand(n, 4, generator=g),
    }
    if spec.modality == "tacff":
        batch["tactile_ff"] = torch.randn(n, *spec.tactile_shape, generator=g)
    else:
        batch["tactile_rgb"] = torch.randint(0, 255, (n, *spec.tactile_shape), generator=g,
                                             dtype=torch.uint8)
    return batch


def bench_one(modality: str, preset: str, train_repeats: int = 5, latency_repeats: int = 20,
              device: str = "cpu") -> dict:
    """Training step (fp32 and bf16 autocast) and ``imagine`` latency at batch 1 and 64,
    on ``device`` (the one-thread latency on the CPU only)."""
    model, spec = _synthetic(modality, preset)
    model.to(device)
    config = model.config
    optimizer = make_optimizer(list(model.parameters()), 1e-4)
    batch = {k: v.to(device) for k, v in _batch(spec, config.batch_size).items()}
    kind = torch.device(device).type

    def train_step(bf16: bool):
        model.train()
        with torch.autocast(kind, dtype=torch.bfloat16, enabled=bf16):
            loss = model.compute_loss(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    row = {"preset": preset, "modality": modality, "batch_size": config.batch_size,
           "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
           "num_inference_steps": config.num_inference_steps,
           "torch_threads": torch.get_num_threads(), "device": str(device)}
    row["train_step_ms_fp32"] = 1e3 * median_seconds(lambda: train_step(False), train_repeats,
                                                     device=device)
    row["train_step_ms_bf16"] = 1e3 * median_seconds(lambda: train_step(True), train_repeats,
                                                     device=device)
    model.eval()
    for n in (1, 64):
        obs = {k: v[:n] for k, v in _batch(spec, n).items()}
        reps = latency_repeats if n == 1 else max(3, latency_repeats // 5)
        row[f"ddim_latency_ms_b{n}"] = 1e3 * median_seconds(lambda o=obs: model.imagine(o), reps,
                                                            device=device)
    row["ddim_latency_ms_b1_1thread"] = None
    if kind != "cpu":
        return row
    # a batch-1 query is dominated by per-layer overhead: one thread avoids sync costs
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        obs = {k: v[:1] for k, v in _batch(spec, 1).items()}
        row["ddim_latency_ms_b1_1thread"] = 1e3 * median_seconds(lambda: model.imagine(obs),
                                                             latency_repeats)
    finally:
        torch.set_num_threads(threads)
    return row


def bench_imagination(modalities=("tacff", "tacrgb"), presets=("quick",), device: str = "cpu"
                      ) -> list[dict]:
    return [bench_one(m, p, device=device) for p in presets for m in modalities]


def format_bench_imagination(rows: list[dict]) -> str:
    head = (f"{'preset':<7}{'modality':<9}{'params(M)':>10}{'train fp32':>12}{'train bf16':>12}"
            f"{'DDIM b1':>10}{'b1 1thr':>9}{'DDIM b64':>10}   (ms; train batch "
            f"{rows[0]['batch_size']}; on {rows[0]['device']})")
    lines = [head]
    for r in rows:
        one_thread = r["ddim_latency_ms_b1_1thread"]
        lines.append(f"{r['preset']:<7}{r['modality']:<9}{r['params_m']:>10.2f}"
                     f"{r['train_step_ms_fp32']:>12.0f}{r['train_step_ms_bf16']:>12.0f}"
                     f"{r['ddim_latency_ms_b1']:>10.1f}"
                     f"{'-' if one_thread is None else f'{one_thread:.1f}':>9}"
                     f"{r['ddim_latency_ms_b64']:>10.0f}")
    return "\n".join(lines)
