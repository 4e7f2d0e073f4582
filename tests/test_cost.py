"""A study's cost before it runs: device profiles, unit costs, the dry run's figures."""

import json

import pytest

from tacimag.cli import main
from tacimag.evaluation.cost import DeviceProfile, format_costs, unit_costs
from tacimag.evaluation.study import StudySettings, build_plan
from tacimag.policy.config import PolicyConfig
from tacimag.sim import TASKS

CONFIGS = ("vision", "ff_real", "ff_imag")


def profile(**changes) -> DeviceProfile:
    fields = dict(device="test GPU", preset="quick", sim_steps_per_s=100.0,
                  imagination_step_s={"tacff": 0.05, "tacrgb": 0.1},
                  imagination_b64_s={"tacff": 0.2, "tacrgb": 0.4}, imagination_batch=64,
                  policy_step_s={"vision": 0.02, "ff_real": 0.03, "ff_imag": 0.04},
                  query_s={"vision": 0.01, "ff_real": 0.01, "ff_imag": 0.02}, policy_batch=64,
                  cpu_cores=16)
    return DeviceProfile(**{**fields, **changes})


def test_each_unit_costs_what_its_model_says():
    settings = StudySettings(episodes=10, policy_steps=1000, policy_batch_size=32,
                             imagination_steps=500, eval_checkpoints=2, eval_inits=5, workers=2)
    units = build_plan("s", ["pih"], list(CONFIGS), [0], "quick", settings)
    costs = unit_costs(units, profile())
    steps = TASKS["pih"].max_episode_steps
    assert costs["collect:pih"] == pytest.approx(10 * steps / 100 / 2)
    assert costs["imagination:pih:tacff"] == pytest.approx(500 * 0.05)
    # each step imagines the teacher's target for a batch of 64 and trains on it
    assert costs["distill:pih:tacff"] == pytest.approx(settings.distill_steps * (0.2 + 0.05))
    # timed at batch 64, trained at 32: half the time per step
    assert costs["policy:pih:ff_imag:seed0"] == pytest.approx(1000 * 0.04 * 32 / 64)
    per_step = 1 / 100 + 0.02 / PolicyConfig.preset("quick", "ff_imag").n_action_steps
    assert costs["evaluate:pih:ff_imag:seed0"] == pytest.approx(10 * steps * per_step / 2)
    assert set(costs) == {u.id for u in units}
    # workers beyond the machine's cores do not run at once
    few_cores = unit_costs(units, profile(cpu_cores=1))
    assert few_cores["collect:pih"] == pytest.approx(2 * costs["collect:pih"])

    text = format_costs(units, costs, {"collect:pih"}, "test")
    total = sum(c for uid, c in costs.items() if uid != "collect:pih")
    assert f"{total / 3600:.1f} unit-hours" in text and "collect" not in text.splitlines()[1]
    walls = text.splitlines()[2].split(": ", 1)[1]
    assert walls.startswith("1: ") and walls.count(",") == 4


def test_the_dry_run_prints_each_units_cost_and_the_total(tmp_path, capsys):
    path = profile().save(tmp_path / "profile.json")
    args = ["study", "--tasks", "pih", "--tactile", "vision", "--seeds", "0",
            "--out", str(tmp_path / "s"), "--dry-run"]
    assert main([*args, "--profile", str(path)]) == 0
    out = capsys.readouterr().out
    assert "[todo] policy:pih:vision:seed0  ~" in out and "unit-hours" in out
    assert "test GPU" in out and not (tmp_path / "s").exists()
    # without a profile, the quick preset is costed as earlier studies' units took
    assert main(args) == 0
    assert "two side by side on 2 CPU cores" in capsys.readouterr().out
    # the paper preset has no such record: the dry run says how to get a profile
    assert main([*args, "--preset", "paper"]) == 0
    assert "tacimag bench profile --preset paper" in capsys.readouterr().out


@pytest.mark.parametrize("content, named", [
    (None, "no such device profile"),
    ("{not json", "not JSON"),
    (json.dumps({"device": "x"}), "missing"),
    (json.dumps({**json.loads(json.dumps(profile().__dict__)), "sim_steps_per_s": -1}),
     "positive finite"),
    (json.dumps({**profile().__dict__, "preset": "paper"}), "paper preset"),
])
def test_a_bad_profile_is_one_error_line(tmp_path, capsys, content, named):
    path = tmp_path / "profile.json"
    if content is not None:
        path.write_text(content)
    code = main(["study", "--tasks", "pih", "--tactile", "vision", "--seeds", "0",
                 "--out", str(tmp_path / "s"), "--dry-run", "--profile", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and named in err[0]


@pytest.mark.parametrize("argv, named", [
    (["study", "--tasks", "pih", "--out", "OUT", "--profile", "p.json"], "--dry-run"),
    (["bench", "sim", "--device", "cpu"], "--device"),
    (["bench", "profile"], "--out"),
    (["bench", "profile", "--out", "EXISTING"], "exists"),
])
def test_misused_cost_options_are_one_error_line(tmp_path, capsys, argv, named):
    (tmp_path / "EXISTING").write_text("mine")
    argv = [str(tmp_path / a) if a in ("OUT", "EXISTING") else a for a in argv]
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and named in err[0]
    assert (tmp_path / "EXISTING").read_text() == "mine" and not (tmp_path / "OUT").exists()
