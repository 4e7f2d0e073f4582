"""The study's console: progress files, time-left estimate, terminal and plain output.

Fast: fake units and fake progress files, no training.
"""

import io
import json
import sys

import pytest

from tacimag.cli import demo_duration_note
from tacimag.evaluation import study
from tacimag.evaluation.executors import LocalExecutor
from tacimag.evaluation.study import Unit, run_units
from tacimag.evaluation.study_progress import (
    Estimate,
    KindCost,
    StudyDisplay,
    StudyProgress,
    format_duration,
    format_left,
    measured_costs,
    schedule_finish,
    text_bar,
)
from tacimag.progress import PROGRESS_FILE_ENV, BarState, ProgressBar, read_progress, write_progress


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def bar(n, total, unit="step", initial=0, elapsed_s=10.0, desc="train"):
    return BarState(desc=desc, n=n, total=total, initial=initial, unit=unit, elapsed_s=elapsed_s)


# a demo-shaped plan: collect, two policies, their evaluations, the report
PLAN = [
    Unit("collect:t", "collect", [], work=50, work_unit="ep"),
    Unit("policy:t:a", "policy", [], deps=["collect:t"], work=1000, work_unit="step"),
    Unit("policy:t:b", "policy", [], deps=["collect:t"], work=1000, work_unit="step"),
    Unit("evaluate:t:a", "evaluate", [], deps=["policy:t:a"], work=60, work_unit="ep"),
    Unit("evaluate:t:b", "evaluate", [], deps=["policy:t:b"], work=60, work_unit="ep"),
    Unit("report", "report", [], deps=["evaluate:t:a", "evaluate:t:b"]),
]


# progress files


def test_a_bar_keeps_its_progress_file_up_to_date(tmp_path, monkeypatch):
    path = tmp_path / "unit.progress.json"
    monkeypatch.setenv(PROGRESS_FILE_ENV, str(path))
    with ProgressBar(total=30, initial=10, desc="policy vision", unit="step") as b:
        opened = read_progress(path)
        b.update(5)
    assert opened == BarState("policy vision", 10, 30, 10, "step", opened.elapsed_s)
    closed = read_progress(path)
    assert (closed.n, closed.total, closed.initial) == (15, 30, 10)
    # iterating (tqdm's own loop) leaves the final count too
    for _ in ProgressBar(range(7), desc="evaluate", unit="ep"):
        pass
    state = read_progress(path)
    assert (state.desc, state.n, state.total, state.unit) == ("evaluate", 7, 7, "ep")
    assert not list(tmp_path.glob("*.tmp"))  # written whole, then moved into place


def test_a_bar_without_the_variable_or_disabled_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.delenv(PROGRESS_FILE_ENV, raising=False)
    ProgressBar(range(3)).close()
    path = tmp_path / "p.json"
    monkeypatch.setenv(PROGRESS_FILE_ENV, str(path))
    for _ in ProgressBar(range(3), disable=True):
        pass
    assert list(tmp_path.iterdir()) == []


def test_a_missing_or_broken_progress_file_reads_as_none(tmp_path):
    assert read_progress(tmp_path / "none.json") is None
    (tmp_path / "half.json").write_text('{"desc": "x", "n": 3')
    assert read_progress(tmp_path / "half.json") is None
    (tmp_path / "other.json").write_text(json.dumps({"n": 3}))
    assert read_progress(tmp_path / "other.json") is None


def test_bar_state_rates():
    b = bar(n=150, total=250, initial=50, elapsed_s=20.0)  # resumed at 50: 100 items in 20 s
    assert b.fraction == pytest.approx(0.6)
    assert b.seconds_per_item == pytest.approx(0.2)
    assert b.remaining_s == pytest.approx(20.0)
    assert bar(n=50, total=250, initial=50).remaining_s is None  # no item done yet
    assert bar(n=3, total=None).fraction is None


# formatting


def test_durations_bars_and_time_left_read_plainly():
    assert [format_duration(s) for s in (0, 42.4, 60, 187, 3599, 3720)] == [
        "0s", "42s", "1m00s", "3m07s", "59m59s", "1h02m"]
    assert text_bar(0.5, 10) == "[#####-----]"
    assert text_bar(1.7, 4) == "[####]" and text_bar(-1, 4) == "[----]"
    assert format_left(Estimate(310, True)) == "~5m10s left"
    assert format_left(Estimate(310, False)) == "more than 5m10s left"
    assert format_left(Estimate(0, False)) == "time left unknown"


# the time-left estimate


def test_the_schedule_is_replayed_with_dependencies_and_jobs():
    durations = {"collect:t": 10, "policy:t:a": 100, "policy:t:b": 200, "evaluate:t:a": 30,
                 "evaluate:t:b": 20, "report": 1}
    # side by side: collect, then the longer policy chain (200 + 20), then the report
    assert schedule_finish(PLAN, set(), {}, durations, jobs=2) == 10 + 200 + 20 + 1
    # one at a time: everything in a row
    assert schedule_finish(PLAN, set(), {}, durations, jobs=1) == sum(durations.values())
    # halfway: one policy has 50 s left, the other is done and evaluating (5 s left)
    done = {"collect:t", "policy:t:b"}
    left = schedule_finish(PLAN, done, {"policy:t:a": 50, "evaluate:t:b": 5}, durations, 2)
    assert left == 50 + 30 + 1


def test_time_left_uses_each_units_own_rate_then_its_kinds(tmp_path):
    clock = FakeClock()
    progress = StudyProgress(PLAN, {"collect:t"}, jobs=2, costs={}, clock=clock)
    files = {uid: tmp_path / f"{uid}.json" for uid in ("policy:t:a", "policy:t:b")}
    for uid, path in files.items():
        progress.start(uid, path)
    clock.now += 30
    # a: 400 of 1000 steps in 20 s (0.05 s/step); b: 100 of 1000 resumed from 0 in 20 s
    write_progress(files["policy:t:a"], bar(400, 1000, elapsed_s=20.0))
    write_progress(files["policy:t:b"], bar(100, 1000, elapsed_s=20.0))
    progress.poll()
    assert progress.unit_left("policy:t:a") == pytest.approx(600 * 0.05)
    assert progress.unit_left("policy:t:b") == pytest.approx(900 * 0.2)
    # no evaluation or report has run and no measured cost is given: a lower bound
    estimate = progress.estimate()
    assert not estimate.exact and estimate.seconds == pytest.approx(180)
    assert "more than 3m00s left" in progress.overall_line()

    # once evaluate:t:a has run (30 s: 6 s of start-up, 60 rollouts in 24 s),
    # evaluate:t:b is expected to cost the same
    progress.finish("policy:t:a")
    progress.start("evaluate:t:a", tmp_path / "e.json")
    clock.now += 30
    write_progress(tmp_path / "e.json", bar(60, 60, unit="ep", elapsed_s=24.0))
    progress.finish("evaluate:t:a")
    assert progress.kind_cost("evaluate") == KindCost(pytest.approx(6.0), pytest.approx(0.4))
    assert progress.unit_left("evaluate:t:b") == pytest.approx(6 + 60 * 0.4)
    progress.costs["report"] = KindCost(2.0, None)  # the measured cost of a kind not run yet
    estimate = progress.estimate()
    assert estimate.exact
    assert estimate.seconds == pytest.approx(900 * 0.2 + 30 + 2)  # b, its evaluation, report
    line = progress.overall_line()
    assert line.startswith("study: 3/6 units done, 1 running | 1m00s elapsed | ~")


def test_a_unit_before_its_first_item_and_in_an_earlier_phase(tmp_path):
    clock = FakeClock()
    costs = {"policy": KindCost(fixed_s=5.0, seconds_per_item=0.1)}
    progress = StudyProgress(PLAN, {"collect:t"}, jobs=2, costs=costs, clock=clock)
    path = tmp_path / "a.json"
    progress.start("policy:t:a", path)
    clock.now += 4
    # starting: what is left of the kind's start-up, then all its steps at the kind's rate
    assert progress.unit_left("policy:t:a") == pytest.approx(1 + 1000 * 0.1)
    assert "starting, 4s so far, ~1m41s left" in progress.unit_line("policy:t:a")
    # imagining the dataset before training: that phase's own time left, then the training
    write_progress(path, bar(300, 1000, unit="frame", elapsed_s=3.0, desc="imagine"))
    progress.poll()
    assert progress.unit_left("policy:t:a") == pytest.approx(700 * 0.01 + 1000 * 0.1)
    assert "300/1000 frame (imagine)" in progress.unit_line("policy:t:a")
    # training opened, no step done yet: the kind's rate at first; the file is not
    # rewritten before the first step, so after 30 s more the bar is 30 s old, and the
    # first step has taken at least that long
    write_progress(path, bar(0, 1000, elapsed_s=0.05))
    progress.poll()
    assert progress.unit_left("policy:t:a") == pytest.approx(1000 * 0.1 - 0.05)
    clock.now += 30
    progress.poll()
    assert progress.bar_open_s("policy:t:a") == pytest.approx(30.05)
    assert progress.unit_left("policy:t:a") == pytest.approx(1000 * 30.05 - 30.05)


def test_the_measured_costs_apply_to_the_quick_preset_only():
    quick = measured_costs("quick")
    assert set(quick) == {"collect", "policy", "evaluate", "report", "imagination",
                          "eval-imagination", "distill"}
    # the demo's two policies: 320.4 s and 416.5 s, of which 310.5 s and 406.4 s for
    # their 3,000 steps each
    assert quick["policy"] == KindCost(pytest.approx(10.0), pytest.approx(716.9 / 6000))
    assert quick["report"] == KindCost(1.0, None)
    assert measured_costs("paper") == {}


# the console


def make_display(tty, clock, interval=60.0):
    progress = StudyProgress(PLAN, set(), jobs=2, costs=measured_costs("quick"), clock=clock)
    stream = io.StringIO()
    return StudyDisplay(progress, stream, tty=tty, plain_interval_s=interval, width=60), stream


def test_on_a_terminal_the_live_lines_are_redrawn_in_place(tmp_path):
    clock = FakeClock()
    display, stream = make_display(True, clock)
    display.message("start collect:t")
    display.progress.start("collect:t", tmp_path / "c.json")
    write_progress(tmp_path / "c.json", bar(20, 50, unit="ep", elapsed_s=10.0, desc="collect t"))
    clock.now += 12
    display.refresh()
    # measured costs: collect 50 x 0.516 s, a policy 10.0 s + 1,000 x 0.119 s, an
    # evaluation 3.85 s + 60 x 1.137 s, the report 1.0 s (the policies side by side)
    rest = (10.0 + 1000 * 716.9 / 6000) + (3.85 + 60 * 136.4 / 120) + 1.0
    first = f"study: 0/6 units done | 0s elapsed | ~{format_duration(50 * 0.516 + rest)} left"
    # after 12 s collect runs at its own 0.5 s an episode: 30 episodes left, 15 s
    overall = f"study: 0/6 units done, 1 running | 12s elapsed | ~{format_duration(15 + rest)} left"
    unit = "  collect:t  [########------------]  40% 20/50 ep, 12s so far, ~15s left"
    # the second drawing moves up over the first (1 line) and erases it; lines fit the width
    assert stream.getvalue() == (f"start collect:t\n{first}\n\x1b[1F\x1b[J"
                                 f"{overall[:59]}\n{unit[:59]}\n")
    display.message("done  collect:t")
    display.close()
    assert stream.getvalue().endswith("\x1b[2F\x1b[J")  # the permanent lines stay above
    display.message("study done")  # after close: a plain line, no live block again
    assert stream.getvalue().endswith("\x1b[2F\x1b[Jstudy done\n")
    assert "\r" not in stream.getvalue()


def test_the_bars_of_units_side_by_side_line_up(tmp_path):
    clock = FakeClock()
    display, _ = make_display(True, clock)
    for uid in ("collect:t", "evaluate:t:a"):
        display.progress.start(uid, tmp_path / f"{uid}.json")
        write_progress(tmp_path / f"{uid}.json", bar(3, 10, unit="ep"))
    display.progress.poll()
    first, second = display.live_lines()[1:]
    assert first.index("[") == second.index("[") == len("  evaluate:t:a  ")


def test_elsewhere_plain_lines_at_an_interval_without_control_characters(tmp_path):
    clock = FakeClock()
    display, stream = make_display(False, clock, interval=60.0)
    display.message("start collect:t")
    display.progress.start("collect:t", tmp_path / "c.json")
    write_progress(tmp_path / "c.json", bar(20, 50, unit="ep", elapsed_s=10.0))
    display.refresh()  # the first refresh prints the status at once
    clock.now += 30
    display.refresh()  # not again before an interval has passed
    clock.now += 31
    display.refresh()
    display.refresh()
    display.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 + 2 + 2
    assert lines[1].startswith("study: 0/6 units done, 1 running | 0s elapsed | ~")
    assert lines[:1] + lines[3:] == ["start collect:t",
                     "study: 0/6 units done, 1 running | 1m01s elapsed | ~3m38s left",
                     "  collect:t   40% 20/50 ep, 1m01s so far, ~15s left"]
    assert "\x1b" not in stream.getvalue() and "\r" not in stream.getvalue()


# the runner with fake units

FAKE_UNIT = """
import sys, time
from tacimag.progress import ProgressBar
for _ in ProgressBar(range(int(sys.argv[1])), desc="fake", unit="step"):
    time.sleep(0.01)
"""


def test_the_runner_shows_start_done_and_progress_of_fake_units(tmp_path, monkeypatch):
    script = tmp_path / "fake_unit.py"
    script.write_text(FAKE_UNIT)
    monkeypatch.setattr(study, "_tacimag", lambda: [sys.executable, str(script)])
    units = [Unit("first", "policy", ["20"], work=20, work_unit="step"),
             Unit("second", "policy", ["30"], deps=["first"], work=30, work_unit="step"),
             Unit("third", "policy", ["10"], deps=["first"], work=10, work_unit="step")]
    root = tmp_path / "study"
    stream = io.StringIO()
    display = StudyDisplay(StudyProgress(units, set(), jobs=2), stream, plain_interval_s=0.0)
    run_units(root, units, set(), LocalExecutor(2), display=display)
    lines = stream.getvalue().splitlines()
    events = [x.split()[:2] for x in lines if x.startswith(("start ", "done "))]
    assert events[:2] == [["start", "first"], ["done", "first"]]  # the others wait for it
    assert sorted(map(tuple, events[2:])) == [("done", "second"), ("done", "third"),
                                              ("start", "second"), ("start", "third")]
    assert "done  first  (" in stream.getvalue() and "1/3 units done)" in stream.getvalue()
    assert any(x.startswith("study: ") for x in lines)  # a status line between them
    for uid, n in (("first", 20), ("second", 30), ("third", 10)):
        assert (root / "units" / f"{uid}.json").is_file()
        state = read_progress(root / "logs" / f"{uid}.progress.json")
        assert (state.n, state.total, state.unit) == (n, n, "step")
    assert "\x1b" not in stream.getvalue()


# make demo's first words


def test_the_demo_says_how_long_it_takes_on_this_machine():
    [line] = demo_duration_note(False, 2, 0.1)
    assert "about 8.3 min on an idle 2-core CPU machine" in line and "BENCHMARKS.md" in line
    lines = demo_duration_note(True, 16, 3.2)
    assert lines[0].startswith("tacimag demo --quick: about ")
    assert "this machine has 16 cores; the figure is for 2" in lines[1]
    assert "load average now 3.2" in lines[2]
