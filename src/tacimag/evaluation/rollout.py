"""``tacimag evaluate``: closed-loop success of a trained policy, the paper's protocol.

The last N checkpoints of a run are each rolled out from the same M
environment initialisations (reset seeds ``INIT_SEED_BASE + i``, shared by
every configuration so that they are compared on the same initial states), in
parallel worker processes. Success is the task's own test. ``eval.json`` holds
every rollout's outcome, the mean success with its 95% Wilson interval, and a
few rollout videos show the cameras and the tactile stream the policy saw
(real or imagined).

``real_touch`` (``*_imag`` runs, ``tacimag evaluate --real-touch``) rolls the
policy out fed the sensor's measured signal instead of its imagination, a
diagnostic that separates what the imagination's errors cost from what the
policy learned. It writes ``eval-real-touch.json`` (``"tactile_feed": "real"``)
and its videos to ``eval-real-touch/``, never the run's ``eval.json``, which
the report reads as the configuration's result.

An ``*_imag`` policy's evaluation also scores its imagination on the states the
policy itself visits (``imagination_at_rollout``): at every query the frame it
imagined is compared with what the simulator's sensor measured there, with the
metrics of ``eval-imagination`` (TacFF: force cosine, MAE, total normal MAE,
contact accuracy, roughness; TacRGB: SSIM, PSNR). ``eval-imagination`` scores
the expert's held-out episodes; a policy drives elsewhere (it presses harder,
winds the controller's target up), and this says how the imagination holds
there.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

INIT_SEED_BASE = 100_000
_worker_state: dict = {}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def newcombe_interval(successes_a: int, n_a: int, successes_b: int, n_b: int,
                      z: float = 1.96) -> tuple[float, float]:
    """95% interval of the difference p_a - p_b of two independent proportions
    (Newcombe 1998, method 10: the hybrid score interval from both Wilson
    intervals). Both intervals excluding zero is not the test; this is."""
    if n_a == 0 or n_b == 0:
        return (float("nan"), float("nan"))
    p_a, p_b = successes_a / n_a, successes_b / n_b
    low_a, high_a = wilson_interval(successes_a, n_a, z)
    low_b, high_b = wilson_interval(successes_b, n_b, z)
    d = p_a - p_b
    return (d - math.sqrt((p_a - low_a) ** 2 + (high_b - p_b) ** 2),
            d + math.sqrt((high_a - p_a) ** 2 + (p_b - low_b) ** 2))


def rollout(runner, env, init_seed: int, record: bool = False) -> dict:
    """One closed-loop episode from ``env.reset(seed=init_seed)``.

    Returns ``init_seed``, ``success``, ``steps``, ``milestones``, ``frames`` (the
    recorded video frames) and ``imagination_pairs``: for a policy that imagines
    its touch, per query the measured and the imagined tactile of that frame
    (TacFF: two (10, 14, 3) arrays; TacRGB: their SSIM and PSNR, not the images).
    """
    from tacimag.evaluation.video import compose_frame
    from tacimag.imagination.config import DATASET_KEY

    obs, info = env.reset(seed=init_seed)
    runner.reset(seed=init_seed)
    frames, pairs, steps = [], [], 0
    modality = runner.policy.tactile.modality
    # an imagined source reads no tactile key (one fed real touch reads the sensor's)
    imagined = runner.policy.config.source == "imagined" and not runner.policy.tactile.reads
    while steps < env.max_episode_steps:
        steps += 1
        queried = not getattr(runner, "queue", True)  # an empty queue: this act() queries
        action = runner.act(obs)
        if imagined and queried and DATASET_KEY[modality] in obs:
            pairs.append(_imagination_pair(obs[DATASET_KEY[modality]], runner.last_tactile,
                                           modality))
        if record:
            extra = None
            if imagined and runner.last_tactile is not None:
                extra = {f"imagined {modality}": runner.last_tactile}
            frames.append(compose_frame(obs, extra_panels=extra))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    milestones = {k: bool(info.get(k, False)) for k in env.task.milestones(env)}
    return {"init_seed": init_seed, "success": bool(info["success"]), "steps": steps,
            "milestones": milestones, "frames": frames, "imagination_pairs": pairs}


def _imagination_pair(real: np.ndarray, imagined: np.ndarray, modality: str) -> tuple:
    """What a rollout keeps of one query's measured and imagined tactile frame."""
    if modality == "tacff":
        return np.asarray(real, np.float32), np.asarray(imagined, np.float32)
    from tacimag.imagination import metrics

    return (float(metrics.ssim_per_image(real, imagined)[0]),
            float(metrics.psnr_per_image(real, imagined)[0]))


def imagination_at_rollout(pairs: list[tuple], modality: str) -> dict:
    """Fidelity of the imagination on the frames a policy queried at, over all rollouts.

    pairs: the rollouts' ``imagination_pairs`` joined. TacFF: ``force_cosine``,
    ``mae_n``, ``total_normal_mae_n``, ``contact_accuracy``, ``roughness_mae`` and
    the real and imagined contact counts (``imagination.metrics``, as
    ``eval-imagination`` defines them); TacRGB: mean ``ssim`` and ``psnr_db``.
    Always ``n_frames``.
    """
    from tacimag.imagination import metrics

    if not pairs:
        return {"n_frames": 0}
    if modality == "tacff":
        real = np.stack([p[0] for p in pairs])
        imagined = np.stack([p[1] for p in pairs])
        errors = metrics.force_field_errors(real, imagined)
        cosine = metrics.force_direction_cosine(real, imagined)["cosine"]
        return {"force_cosine": cosine, **{k: errors[k] for k in (
            "mae_n", "total_normal_mae_n", "contact_accuracy", "roughness_mae",
            "n_contact_frames_real", "n_contact_frames_imagined", "n_frames")}}
    values = np.array(pairs, dtype=np.float64)
    return {"ssim": float(values[:, 0].mean()), "psnr_db": float(values[:, 1].mean()),
            "n_frames": len(values)}


def _init_worker(run_dir: str, task: str, preset: str, sim_overrides: dict,
                 device: str = "cpu", real_touch: bool = False) -> None:
    import torch

    import tacimag.sim as sim

    torch.set_num_threads(1)  # one process per core
    _worker_state.update(run_dir=run_dir, runners={}, device=device, real_touch=real_touch,
                         env=sim.make(task, preset=preset, **sim_overrides))


def _worker_rollout(job: tuple[str, int, bool]) -> dict:
    from tacimag.policy.deploy import PolicyRunner

    weights, init_seed, record = job
    runners = _worker_state["runners"]
    if weights not in runners:
        runners[weights] = PolicyRunner.load(_worker_state["run_dir"], weights,
                                             device=_worker_state["device"],
                                             real_touch=_worker_state["real_touch"])
    result = rollout(runners[weights], _worker_state["env"], init_seed, record)
    result["checkpoint"] = Path(weights).parent.name
    return result


def evaluate_policy(run_dir: str, checkpoints: int = 10, inits: int = 50, workers: int = 2,
                    videos: int = 2, out: str | None = None, progress: bool = True,
                    device: str = "auto", real_touch: bool = False) -> dict:
    from tacimag.checksum import sealed
    from tacimag.data.store import EpisodeStore
    from tacimag.evaluation.video import write_frames
    from tacimag.models.checkpoint import CheckpointError, write_json
    from tacimag.models.training import resolve_device
    from tacimag.models.validation import check_int
    from tacimag.policy.config import TACTILE_CONFIGS
    from tacimag.policy.pretrained import (
        check_real_touch,
        policy_checkpoints,
        read_policy_config,
    )
    from tacimag.progress import ProgressBar
    from tacimag.sim.tasks import TASKS

    for name, value, least in (("checkpoints", checkpoints, 1), ("inits", inits, 1),
                               ("workers", workers, 1), ("videos", videos, 0)):
        check_int(name, value, least)
    resolve_device(device)  # here, not in every worker
    meta = read_policy_config(run_dir)
    if real_touch:  # here, before the workers start
        check_real_touch(run_dir, meta.get("tactile"))
    kept = policy_checkpoints(run_dir)
    if not kept:
        raise CheckpointError(f"{run_dir}: no policy checkpoints")
    chosen = kept[-checkpoints:]
    data_attrs = EpisodeStore.open(meta["data"]["path"]).attrs
    task = data_attrs["task"]
    source = data_attrs.get("source", "tacimag.sim")
    if source != "tacimag.sim" or task not in TASKS:
        # e.g. a store imported from ManiFeel: its scenes are not in the simulator
        raise ValueError(f"{run_dir}: the policy was trained on {source} data of task "
                         f"{task!r}; closed-loop evaluation runs the simulator's tasks "
                         f"({', '.join(sorted(TASKS))}) on data it collected")
    sim_config = data_attrs.get("sim_config", {})
    overrides = {k: sim_config[k] for k in ("camera_height", "camera_width", "tactile_height",
                                            "tactile_width", "sensor_side", "calibration")
                 if k in sim_config}
    jobs = [(str(w), INIT_SEED_BASE + i, w == chosen[-1] and i < videos)
            for w in chosen for i in range(inits)]
    started = time.time()
    results = []
    ctx = mp.get_context("spawn")
    with ctx.Pool(max(1, workers), initializer=_init_worker,
                  initargs=(str(run_dir), task, "quick", overrides, device, real_touch)) as pool:
        for result in ProgressBar(pool.imap(_worker_rollout, jobs), total=len(jobs),
                           desc=f"evaluate {meta['tactile']}", disable=not progress, unit="ep"):
            results.append(result)
    name = "eval-real-touch" if real_touch else "eval"
    out_dir = Path(out or run_dir) / name
    out_dir.mkdir(parents=True, exist_ok=True)
    video_files = []
    for r in results:
        if r["frames"]:
            path = out_dir / f"rollout_{r['checkpoint']}_init{r['init_seed']}.mp4"
            write_frames(r["frames"], path, fps=20, overwrite=True)
            video_files.append(str(path))
        r.pop("frames")
    pairs = [pair for r in results for pair in r.pop("imagination_pairs")]
    report = {
        "run": str(Path(run_dir).resolve()), "task": task, "tactile": meta["tactile"],
        "checkpoints": [w.parent.name for w in chosen], "inits": inits,
        "init_seeds": [INIT_SEED_BASE + i for i in range(inits)],
        **summarise_rollouts(results, [w.parent.name for w in chosen]), "rollouts": results,
        "videos": video_files,
        "duration_s": time.time() - started,
        **({"tactile_feed": "real"} if real_touch else {}),
    }
    if TACTILE_CONFIGS[meta["tactile"]][1] == "imagined" and not real_touch:
        report["imagination_at_rollout"] = imagination_at_rollout(
            pairs, TACTILE_CONFIGS[meta["tactile"]][0])
    # sealed: the report refuses a file whose numbers were edited or damaged since
    write_json(sealed(report), Path(out or run_dir) / f"{name}.json")
    return report


def summarise_rollouts(rollouts: list[dict], checkpoints: list[str]) -> dict:
    """The numbers of an ``eval.json`` that follow from its rollouts.

    rollouts: dicts with ``checkpoint``, ``success`` and ``milestones`` (name ->
    bool; absent in files written before milestones). Returns ``n_rollouts``,
    ``successes``, ``success_rate``, ``wilson95``, ``per_checkpoint`` (name ->
    rate), ``milestones`` (name -> successes, rate, wilson95) and
    ``per_checkpoint_milestones`` (name -> milestone -> rate). The report
    recomputes them to check a file it reads.
    """
    n = len(rollouts)
    hits = sum(r["success"] for r in rollouts)
    names = list(rollouts[0].get("milestones", {})) if rollouts else []
    per_checkpoint, per_checkpoint_milestones = {}, {}
    for name in checkpoints:
        mine = [r for r in rollouts if r["checkpoint"] == name]
        per_checkpoint[name] = sum(r["success"] for r in mine) / len(mine)
        per_checkpoint_milestones[name] = {
            k: sum(r["milestones"][k] for r in mine) / len(mine) for k in names}
    milestones = {}
    for key in names:
        reached = sum(r["milestones"][key] for r in rollouts)
        milestones[key] = {"successes": reached, "rate": reached / n,
                           "wilson95": list(wilson_interval(reached, n))}
    return {"n_rollouts": n, "successes": hits, "success_rate": hits / n,
            "wilson95": list(wilson_interval(hits, n)), "per_checkpoint": per_checkpoint,
            "milestones": milestones, "per_checkpoint_milestones": per_checkpoint_milestones}


def format_eval(report: dict) -> str:
    low, high = report["wilson95"]
    extra = "".join(f", {k} {m['rate']:.2f} [{m['wilson95'][0]:.2f}, {m['wilson95'][1]:.2f}]"
                    for k, m in report.get("milestones", {}).items())
    return (f"{report['task']} {report['tactile']}: success {report['success_rate']:.2f} "
            f"[{low:.2f}, {high:.2f}]{extra} over {report['n_rollouts']} rollouts "
            f"({len(report['checkpoints'])} checkpoints x {report['inits']} inits)")
