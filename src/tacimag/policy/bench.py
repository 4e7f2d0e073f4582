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

``tacimag bench serve``: the same query through ``tacimag serve`` on
localhost (server thread and client in this process) against the in-process
``PolicyRunner``, and the server's throughput with several clients at once.
"""

from __future__ import annotations

import copy
import threading
import time

import numpy as np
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
        task="bench", camera_keys=("rgb_wrist",), camera_shapes=((cam, cam),),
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
              query_repeats: int = 10, device: str = "cpu", ddpm: bool = True) -> dict:
    """Training step at the preset's batch and batch-1 queries of one configuration,
    on ``device`` (the batch-1 queries with one torch thread where that is the CPU);
    ``ddpm=False`` skips the 100-step DDPM query (None in the row)."""
    policy = _policy(tactile, preset).to(device)
    batch = _obs(policy, policy.config.batch_size, preset)
    trained, precompute_ms = policy, None
    if isinstance(policy.tactile, ImaginedTactile) and policy.config.imagination_samples > 0:
        trained, batch, precompute_ms = _precomputed(policy, batch, preset)
    size = policy.config.image_size
    if size:  # train_policy resizes the dataset's camera once, before training
        camera = batch["rgb_wrist"]
        batch = {**batch, "rgb_wrist": resize_camera(camera.flatten(0, 1), size).reshape(
            *camera.shape[:2], *size, 3)}
    batch = {k: v.to(device) for k, v in batch.items()}
    optimizer = make_optimizer([p for p in policy.parameters() if p.requires_grad], 1e-4)

    def train_step():
        trained.train()
        loss = trained.compute_loss(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    row = {"preset": preset, "tactile": tactile, "batch_size": policy.config.batch_size,
           "params_m": sum(p.numel() for p in policy.parameters()) / 1e6,
           "torch_threads": torch.get_num_threads(), "device": str(device)}
    row["train_step_ms"] = 1e3 * median_seconds(train_step, train_repeats, device=device)
    row["precompute_ms_per_frame"] = precompute_ms
    policy.eval()
    one = {k: v[:1] for k, v in _obs(policy, 1, preset).items() if k != "action"}
    threads = torch.get_num_threads()
    on_cpu = torch.device(device).type == "cpu"
    if on_cpu:
        torch.set_num_threads(1)  # batch-1 queries: one thread avoids synchronisation overhead
    try:
        row["query_ms_ddim10"] = 1e3 * median_seconds(lambda: policy.predict_actions(one),
                                                 query_repeats, device=device)
        row["query_ms_ddpm100"] = None
        if ddpm:
            ddpm_policy = copy.copy(policy)
            ddpm_policy.sampler = DDPMScheduler.from_config(policy.noise_scheduler.config)
            row["query_ms_ddpm100"] = 1e3 * median_seconds(
                lambda: ddpm_policy.predict_actions(one, num_steps=100),
                max(3, query_repeats // 3), device=device)
    finally:
        torch.set_num_threads(threads)
    return row


def bench_policy(tactiles=tuple(TACTILE_CONFIGS), presets=("quick",), device: str = "cpu",
                 ddpm: bool = True) -> list[dict]:
    return [bench_one(t, p, device=device, ddpm=ddpm) for p in presets for t in tactiles]


def format_bench_policy(rows: list[dict]) -> str:
    lines = [f"{'preset':<7}{'tactile':<10}{'params(M)':>10}{'train step':>12}"
             f"{'imagine/frame':>15}{'query DDIM10':>14}{'query DDPM100':>15}   (ms; train "
             f"batch {rows[0]['batch_size']}; imagine/frame: the one-off precomputation of "
             f"*_imag; queries at batch 1; on {rows[0]['device']})"]
    for r in rows:
        pre = r.get("precompute_ms_per_frame")
        lines.append(f"{r['preset']:<7}{r['tactile']:<10}{r['params_m']:>10.2f}"
                     f"{r['train_step_ms']:>12.0f}{'-' if pre is None else f'{pre:.1f}':>15}"
                     f"{r['query_ms_ddim10']:>14.1f}{r['query_ms_ddpm100']:>15.1f}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- bench serve
def _serve_obs(spec: dict, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A random observation that meets a server's contract (``observation_spec``)."""
    out = {}
    for key, want in spec.items():
        if want.dtype == "uint8":
            out[key] = rng.integers(0, 256, want.shape, dtype=np.uint8)
        else:
            out[key] = rng.uniform(-0.05, 0.05, want.shape).astype(want.dtype)
    return out


def _client_throughput(url: str, obs: dict, clients: int, queries: int,
                       n_action_steps: int) -> float:
    """Model queries per second with ``clients`` sessions at once, each running
    ``queries`` episodes of one query and ``n_action_steps - 1`` queued steps."""
    from tacimag.policy.client import RemotePolicy

    policies = [RemotePolicy(url) for _ in range(clients)]
    start = threading.Barrier(clients + 1)

    def work(policy):
        start.wait()
        for _ in range(queries):
            policy.reset()
            for _ in range(n_action_steps):
                policy.act(obs)

    threads = [threading.Thread(target=work, args=(p,)) for p in policies]
    for thread in threads:
        thread.start()
    start.wait()
    began = time.perf_counter()
    for thread in threads:
        thread.join()
    seconds = time.perf_counter() - began
    for policy in policies:
        policy.close()
    return clients * queries / seconds


def bench_serve_one(policy: DiffusionPolicy, label: dict, repeats: int = 20, clients: int = 4,
                    queries_per_client: int = 6) -> dict:
    """Round trips through ``tacimag serve`` on localhost against the in-process runner.

    Batch 1, one torch thread. Each repeat runs one episode of ``n_action_steps``
    control steps in process and then remotely: the first step is a *query*
    (the model runs), the others *steps* (a queued action is popped), so a
    remote step is the serving path alone: request packed, sent, checked
    against the contract, answered, unpacked. A remote query runs that same
    path around the same model call, hence ``overhead_ms`` = remote step minus
    in-process step (medians). ``query_difference_ms``, the difference of the
    query medians, says the same where the machine is quiet; under load the
    model's own spread swamps it.
    """
    from tacimag.policy.client import RemotePolicy
    from tacimag.policy.deploy import PolicyRunner
    from tacimag.policy.protocol import PROTOCOL_VERSION, pack
    from tacimag.policy.server import PolicyServer, ServeConfig

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as bench policy's queries: batch 1, one thread
    server = PolicyServer(policy, ServeConfig(port=0))
    n_steps = policy.config.n_action_steps
    try:
        url = server.start()
        obs = _serve_obs(server.spec, np.random.default_rng(0))
        local, remote = PolicyRunner(policy), RemotePolicy(url)
        timings: dict[str, list[float]] = {k: [] for k in ("local_query", "remote_query",
                                                           "local_step", "remote_step")}
        for i in range(repeats + 1):  # the first episode of each warms up
            for name, runner in (("local", local), ("remote", remote)):
                runner.reset()
                for step in range(n_steps):
                    began = time.perf_counter()
                    runner.act(obs)
                    if i:
                        phase = "query" if step == 0 else "step"
                        timings[f"{name}_{phase}"].append(time.perf_counter() - began)
        remote.close()
        ms = {k: float(1e3 * np.median(v)) for k, v in timings.items()}
        row = {**label, "torch_threads": 1, "repeats": repeats,
               "request_bytes": len(pack({"version": PROTOCOL_VERSION, "kind": "act",
                                          "obs": obs})),
               "in_process_query_ms": ms["local_query"], "remote_query_ms": ms["remote_query"],
               "query_difference_ms": ms["remote_query"] - ms["local_query"],
               "in_process_step_ms": ms["local_step"], "remote_step_ms": ms["remote_step"],
               "overhead_ms": ms["remote_step"] - ms["local_step"],
               "clients": clients, "n_action_steps": n_steps}
        row["queries_per_s_1_client"] = _client_throughput(url, obs, 1, queries_per_client,
                                                           n_steps)
        row[f"queries_per_s_{clients}_clients"] = _client_throughput(
            url, obs, clients, queries_per_client, n_steps)
        row[f"actions_per_s_{clients}_clients"] = (row[f"queries_per_s_{clients}_clients"]
                                                  * n_steps)
    finally:
        server.stop()
        torch.set_num_threads(threads)
    return row


def bench_serve(tactiles=("vision", "ff_imag"), presets=("quick",), run: str | None = None,
                clients: int = 4) -> list[dict]:
    """``bench_serve_one`` for synthetic untrained policies of the presets' shapes, or a run."""
    if run is not None:
        from tacimag.policy.pretrained import load_policy

        policy = load_policy(run)
        return [bench_serve_one(policy, {"run": str(run), "tactile": policy.config.tactile},
                                clients=clients)]
    return [bench_serve_one(_policy(t, p), {"preset": p, "tactile": t}, clients=clients)
            for p in presets for t in tactiles]


def format_bench_serve(rows: list[dict]) -> str:
    n = rows[0]["clients"]
    lines = [f"{'what':<16}{'request':>9}{'query local':>13}{'query remote':>14}"
             f"{'step local':>12}{'step remote':>13}{'overhead':>10}{'q/s 1 client':>14}"
             f"{f'q/s {n} clients':>16}   (ms, medians, batch 1, 1 torch thread; step: a "
             "queued action; overhead: remote minus local step; q/s: model queries per second)"]
    for r in rows:
        what = r.get("run") or f"{r['preset']} {r['tactile']}"
        lines.append(f"{what:<16}{r['request_bytes'] / 1024:>7.1f}kB"
                     f"{r['in_process_query_ms']:>13.1f}{r['remote_query_ms']:>14.1f}"
                     f"{r['in_process_step_ms']:>12.2f}{r['remote_step_ms']:>13.2f}"
                     f"{r['overhead_ms']:>10.2f}{r['queries_per_s_1_client']:>14.1f}"
                     f"{r[f'queries_per_s_{n}_clients']:>16.1f}")
    return "\n".join(lines)
