"""Which sensor tells the scripted expert's decision? A linear probe per sensor.

Issue 9 asks that every decision a policy must copy be readable from what the
robot senses, not from privileged simulator state. This script measures it: it
runs the expert, records each sensor's observation at the moment the expert
decides, and fits a ridge probe (per sensor, episodes held out by 5-fold
cross-validation) from that observation to the decision:

* ``pih``, ``usb``, ``plug``: the lateral correction the expert makes after the
  first touch (the direction from the part's tip to the hole's axis). Score:
  the median angle between the probe's and the true direction, and the
  fraction within 45 deg (a blind guess: 90 deg and 0.25).
* ``sorting``, ``sorting_blind``: the ball's identity (which bowl), at the
  first step the pads feel the ball, before the expert lifts it. Score: the
  held-out accuracy (a blind guess: the larger class's share).
* ``bulb`` and ``gear``: a switch the expert makes on a contact: whether the
  bulb is home (stop turning, let go) or not (turn again); whether the gear's
  teeth have met the fixed gear's (stop lowering, turn into phase) or not
  (lower again). Two observations per episode, the step the expert switches
  and the step before it, when it went on. Score: the held-out accuracy (a
  blind guess: 0.5).

A linear probe is a lower bound on what a policy's encoder can read.
``--imagination MODEL`` adds the stage-1 model's imagined tactile as one more
"sensor", imagined from the same frame's cameras and proprioception: whether
imagination carries the decision that real touch carries (it can carry only
what its inputs show). ``--first-seed`` moves the episodes' seeds off those of
the model's training store (``collect --seed 0`` uses 0..N-1).
``--after K`` probes the observation K steps after the first touch instead,
against the correction still needed then: whether the cue lasts while the
expert corrects, or shows in the one frame of the touch only.

    python scripts/decision_probe.py --task pih --episodes 300 [--after 3]
    python scripts/decision_probe.py --task pih --episodes 200 --first-seed 50000 \
        --imagination runs/imag-pih
    python scripts/decision_probe.py --task bulb --episodes 80 --first-seed 50000 \
        --imagination runs/imag-bulb
    python scripts/decision_probe.py --task gear --episodes 80 --first-seed 50000
"""

from __future__ import annotations

import argparse

import numpy as np

from tacimag.imagination.model import TRACKING_KEYS, tracking_error
from tacimag.sim import make

SENSORS = ("rgb_wrist", "rgb_front", "tactile_ff", "tactile_rgb")
# proprioception the policies observe: the controller's target minus the TCP (both
# observed), which the stage-1 model reads as its tracking error
TRACKING = "ee_target_pos - ee_pos"
# every proprioceptive key a policy observes, side by side
PROPRIOCEPTION = ("ee_pos", "ee_quat", "ee_target_pos", "gripper")
PROPRIO = "proprioception"
INSERTION = ("pih", "usb", "plug")
SORTING = ("sorting", "sorting_blind")
# task -> (the decision, the expert's phase before the switch, after it)
SWITCHES = {"bulb": ("home-or-not", "turn", "let_go"),
            "gear": ("teeth-met-or-not", "descend_teeth", "align")}


def needed_correction(env) -> np.ndarray:
    """(2,) metres: from the part's tip to the hole's axis, in the table plane."""
    task = env.task
    if task.name == "pih":
        return task.hole_bottom(env)[:2] - task.peg_bottom(env)[:2]
    return task.port_mouth(env)[0][:2] - task.plug_tip(env)[0][:2]


def record(task: str, episodes: int, after: int = 0, first_seed: int = 0,
           raw_keys: tuple[str, ...] = ()
           ) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Observations at the decision, the decision, the raw frames and the episodes:
    (sensor -> (N, D), (N, k), key -> (N, ...), (N,)).

    ``raw_keys`` (an imagination model's inputs) are kept as observed, unflattened.

    With ``after`` > 0 (insertion tasks): the observation that many steps after
    the decision, and the correction still needed then; episodes whose
    correction is over by then are left out.
    ``bulb`` and ``gear`` give two rows per episode (the step before the switch,
    then the switch); the episodes (N,) let the probe hold out whole episodes.
    """
    env = make(task)
    observed = {key: [] for key in SENSORS + (TRACKING, PROPRIO)}
    raw = {key: [] for key in raw_keys}
    decisions, episode_of = [], []

    def keep(obs: dict, decision: np.ndarray, seed: int) -> None:
        for key in SENSORS:
            observed[key].append(obs[key].astype(np.float32).ravel())
        observed[TRACKING].append(tracking_error(
            {k: np.asarray(obs[k], np.float32)[None] for k in TRACKING_KEYS})[0])
        observed[PROPRIO].append(np.concatenate(
            [np.asarray(obs[k], np.float32).ravel() for k in PROPRIOCEPTION]))
        for key in raw_keys:
            raw[key].append(np.array(obs[key]))
        decisions.append(decision)
        episode_of.append(seed)

    for seed in range(first_seed, first_seed + episodes):
        obs, _ = env.reset(seed=seed)
        expert = env.task.expert(env, np.random.default_rng(seed))
        since = None  # steps since the decision
        previous = obs
        for _ in range(env.task.max_episode_steps):
            before = expert.phase
            action = expert.act(obs)
            if task in SWITCHES:
                # the expert reads the contact (privileged) from the state of the
                # observation it acts on
                _, switch_from, switch_to = SWITCHES[task]
                if before == switch_from and expert.phase == switch_to:
                    keep(previous, np.array([-1.0]), seed)  # it went on once more
                    keep(obs, np.array([1.0]), seed)  # it switches
                    break
                previous = obs
                obs, *_ = env.step(action)
                continue
            obs, *_ = env.step(action)
            if task in INSERTION:
                if since is None and before == "descend" and expert.phase == "correct":
                    since = 0
                elif since is not None:
                    since += 1
                if since is not None and expert.phase != "correct":
                    break  # corrected before ``after`` steps
                decided = since == after
                decision = needed_correction(env)
            else:
                # the first step both pads feel the ball: grasped, not yet lifted
                decided = before == "close" and obs["tactile_ff"][..., 0].sum() > 0.5
                decision = np.array([1.0 if env.task.identity == "golf" else -1.0])
            if decided:
                keep(obs, decision, seed)
                break
    env.close()
    return ({k: np.array(v) for k, v in observed.items()}, np.array(decisions),
            {k: np.stack(v) for k, v in raw.items()}, np.array(episode_of))


def ridge_predictions(features: np.ndarray, targets: np.ndarray, groups: np.ndarray,
                      lam: float = 100.0, folds: int = 5) -> np.ndarray:
    """Held-out predictions (N, k) of a ridge probe on standardised features,
    every group (N,) (an episode) held out whole.

    Kernel form: the features (up to 57,600) far outnumber the episodes.
    """
    predictions = np.zeros_like(targets)
    _, group_index = np.unique(groups, return_inverse=True)
    fold_of = group_index % folds
    for fold in range(folds):
        test = fold_of == fold
        mean, std = features[~test].mean(0), features[~test].std(0) + 1e-6
        train_x, test_x = (features[~test] - mean) / std, (features[test] - mean) / std
        gram = train_x @ train_x.T
        dual = np.linalg.solve(gram + lam * np.eye(len(gram)), targets[~test])
        predictions[test] = test_x @ (train_x.T @ dual)
    return predictions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, choices=INSERTION + SORTING + tuple(SWITCHES))
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--after", type=int, default=0,
                        help="insertion tasks: probe this many steps after the first touch")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="seed of the first episode (keep clear of a model's training store)")
    parser.add_argument("--imagination", metavar="MODEL",
                        help="also probe this stage-1 model's imagined tactile")
    args = parser.parse_args()
    model = None
    if args.imagination:
        from tacimag.imagination.pretrained import load_pretrained

        model = load_pretrained(args.imagination)
    inputs = model.required_keys if model is not None else ()
    observed, decisions, raw, episode_of = record(args.task, args.episodes, args.after,
                                                  args.first_seed, inputs)
    print(f"{args.task}: {len(decisions)} decisions from {len(set(episode_of))} of "
          f"{args.episodes} expert episodes")
    sensors = SENSORS + (TRACKING, PROPRIO)
    if model is not None:
        imagined = model.imagine_dataset(raw, samples=1, seed=0)[:, 0]
        name = f"imagined {model.spec.modality}"
        observed[name] = imagined.reshape(len(imagined), -1).astype(np.float32)
        sensors += (name,)
    for key in sensors:
        predicted = ridge_predictions(observed[key], decisions, episode_of)
        if args.task in INSERTION:
            cosine = (predicted * decisions).sum(1) / (
                np.linalg.norm(predicted, axis=1) * np.linalg.norm(decisions, axis=1) + 1e-12)
            angle = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
            print(f"  {key:22s} median angle error {np.median(angle):5.1f} deg, "
                  f"within 45 deg {np.mean(angle < 45):.2f}")
        else:
            accuracy = np.mean(np.sign(predicted[:, 0]) == decisions[:, 0])
            majority = max(np.mean(decisions[:, 0] > 0), np.mean(decisions[:, 0] < 0))
            decision = SWITCHES[args.task][0] if args.task in SWITCHES else "identity"
            print(f"  {key:22s} {decision} accuracy {accuracy:.2f} "
                  f"(majority class {majority:.2f})")


if __name__ == "__main__":
    main()
