"""The study report: ``report.md`` and a self-contained ``report.html`` of a study folder.

:func:`write_report` reads what ``tacimag study`` left in a study folder::

    {study}/study.json                          what was asked for (tasks, configurations, seeds...)
    {study}/units/{unit_id}.json                one per finished unit of work (with its duration)
    {study}/data/{task}.zarr                    the task's dataset
    {study}/{task}/imag-{tacff|tacrgb}/         imagination model (+ metrics.json, samples.png...)
    {study}/{task}/imag-{modality}-student/     its few-step student (+ metrics.json), if any
    {study}/{task}/{tactile}/seed{s}/eval.json  policy evaluation (+ eval/*.mp4 rollout videos)

and writes, next to them, ``report.md``, ``report.html`` and ``figures/``:

1. success rates per configuration x task (the paper's Table I), with group averages;
2. imagination fidelity per task (the paper's Table III) with the trivial baselines
   (and the few-step student the ``*_imag`` policies read, where the study distilled one);
3. ``figures/improvement.png``: success-rate gain over ``vision`` per task group (Fig. 4);
4. ``figures/strip_{task}_{modality}.png``: real vs imagined tactile over a held-out
   episode, plus the model folder's ``samples.png`` and ``denoising.png``;
5. a few rollout videos per configuration (HTML only; the Markdown links the files);
6. what was run: versions, settings, per-unit durations, machine, start and finish.

The paper's own numbers (ManiFeel benchmark on IsaacGym) sit beside ours wherever the
paper reports the same task; they come from another simulator, so compare trends, not
absolute values. Anything missing (a configuration not run, a model without metrics,
an unreadable file) is shown as "not run" or listed under warnings, never raised.
An ``eval.json`` is checked before it counts: its keys (none unknown, none of the first
format's missing), every number that follows from its rollouts (``success_rate`` is
``successes / n_rollouts``, the per-checkpoint and milestone rates, the Wilson intervals),
and its seal (``json_sha256``) where it has one; files written before the seal are read
after the other checks. A file that fails is left out with a one-line warning.

The HTML embeds every image (PNG data URIs) and video (MP4 data URIs, or a downscaled
MP4 / animated GIF when a file is big) and has inline CSS only: it opens from disk,
offline, and can be mailed as one file. :func:`format_report_summary` gives the few
lines a command line prints after writing it.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from tacimag.checksum import JSON_SEAL, seal_problem

__all__ = [
    "CONFIG_LABELS",
    "PAPER_FIDELITY",
    "PAPER_FIDELITY_AVERAGE",
    "PAPER_SUCCESS",
    "TASK_GROUPS",
    "format_report_summary",
    "write_report",
]

# --------------------------------------------------------------------------- #
# Names, groups and the paper's numbers
# --------------------------------------------------------------------------- #
TASK_GROUPS: dict[str, tuple[str, ...]] = {
    "contact-sensitive": ("usb", "plug", "pih", "gear", "bulb"),
    "texture-sensitive": ("sorting",),
}
TASK_LABELS = {"usb": "USB insertion", "plug": "Power-plug insertion", "pih": "Peg-in-hole",
               "gear": "Gear assembly", "bulb": "Bulb installation", "sorting": "Ball sorting",
               "sorting_blind": "Ball sorting, blind (control)"}
CONFIG_ORDER = ("vision", "rgb_real", "ff_real", "rgb_imag", "ff_imag")
CONFIG_LABELS = {"vision": "Vision", "rgb_real": "Vision + TacRGB", "ff_real": "Vision + TacFF",
                 "rgb_imag": "Vision + TacRGB (imag.)", "ff_imag": "Vision + TacFF (imag.)"}
MODALITIES = ("tacff", "tacrgb")
MODALITY_LABELS = {"tacff": "TacFF", "tacrgb": "TacRGB"}
IMAGINED_CONFIG = {"tacff": "ff_imag", "tacrgb": "rgb_imag"}

OURS = "ours (tacimag sim)"
PAPER = "paper (ManiFeel/IsaacGym)"
LEGEND = f"Columns 'ours' = {OURS}, 'paper' = {PAPER}."

#: The paper's Table I: success rate (%) in simulation, configuration -> task -> value.
PAPER_SUCCESS: dict[str, dict[str, float]] = {
    config: dict(zip(("usb", "plug", "pih", "gear", "bulb", "sorting"), values))
    for config, values in {
        "vision": (52.7, 52.5, 24.4, 60.7, 75.2, 56.1),
        "rgb_real": (51.8, 59.4, 16.3, 53.4, 77.8, 63.5),
        "ff_real": (57.5, 63.0, 29.2, 57.8, 82.4, 59.1),
        "rgb_imag": (53.3, 52.3, 23.8, 55.1, 75.0, 59.7),
        "ff_imag": (56.2, 61.2, 31.3, 58.7, 80.2, 57.5),
    }.items()
}
#: The paper's Table III: task -> (TacFF cosine, TacRGB SSIM, TacRGB LPIPS).
PAPER_FIDELITY: dict[str, tuple[float, float, float]] = {
    "usb": (0.854, 0.952, 0.138), "plug": (0.963, 0.972, 0.107), "pih": (0.937, 0.960, 0.158),
    "gear": (0.897, 0.920, 0.178), "bulb": (0.793, 0.973, 0.153),
    "sorting": (0.896, 0.942, 0.207),
}
PAPER_FIDELITY_AVERAGE = (0.890, 0.953, 0.157)

NOT_RUN = "not run"
STRIP_FRAMES = 8
STRIP_PANEL_HEIGHT = 120
MAX_HTML_MB = 30.0
MAX_VIDEO_MB = 3.0
VIDEOS_PER_CONFIG = 2

_SEED_DIR = re.compile(r"seed(\d+)$")


# --------------------------------------------------------------------------- #
# Reading the study folder
# --------------------------------------------------------------------------- #
@dataclass
class SeedResult:
    seed: int
    success_rate: float
    successes: int
    n_rollouts: int
    checkpoints: int
    inits: int
    duration_s: float
    videos: list[Path]
    milestones: dict[str, int] = field(default_factory=dict)  # name -> rollouts that reached it
    # *_imag runs: the imagination against the sensor at the rollouts' queries
    imagination_at_rollout: dict | None = None


@dataclass
class Cell:
    """One task x configuration: its seeds' evaluations and the summary statistics."""

    seeds: list[SeedResult]
    expected_seeds: int

    @property
    def mean(self) -> float:
        """Mean over seeds of each seed's success rate (0..1)."""
        return float(np.mean([s.success_rate for s in self.seeds]))

    @property
    def pooled(self) -> tuple[int, int] | None:
        if any(s.successes is None or not s.n_rollouts for s in self.seeds):
            return None
        return sum(s.successes for s in self.seeds), sum(s.n_rollouts for s in self.seeds)

    @property
    def wilson(self) -> tuple[float, float] | None:
        from tacimag.evaluation.rollout import wilson_interval

        pooled = self.pooled
        return None if pooled is None else wilson_interval(*pooled)


@dataclass
class Study:
    root: Path
    meta: dict
    tasks: list[str]
    configs: list[str]
    seeds: list[int]
    cells: dict[tuple[str, str], Cell]
    fidelity: dict[tuple[str, str], dict]  # (task, modality) -> metrics.json
    models: dict[tuple[str, str], Path]  # (task, modality) -> model folder (config.json present)
    units: list[dict]
    warnings: list[str] = field(default_factory=list)
    # (task, modality) -> metrics.json of the few-step student the *_imag policies read
    student_fidelity: dict[tuple[str, str], dict] = field(default_factory=dict)


def _read_json(path: Path, warnings: list[str]) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        warnings.append(f"{path}: unreadable ({exc.__class__.__name__}: {exc})")
        return None
    if not isinstance(data, dict):
        warnings.append(f"{path}: not a JSON object")
        return None
    return data


def _ordered(names, preferred) -> list[str]:
    names = list(dict.fromkeys(str(n) for n in names))
    rank = {n: i for i, n in enumerate(preferred)}
    return sorted(names, key=lambda n: (rank.get(n, len(rank)), names.index(n)))


def _number(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _video_path(raw: str, seed_dir: Path) -> Path | None:
    p = Path(raw)
    for candidate in (p, seed_dir / p, seed_dir / "eval" / p.name, seed_dir / p.name):
        if candidate.is_file():
            return candidate
    return None


# eval.json (``tacimag evaluate``): the keys every version wrote, those added later (an
# older file lacks them), and each rollout's. Anything else is a damaged or foreign file.
_EVAL_KEYS = frozenset({"run", "task", "tactile", "checkpoints", "inits", "init_seeds",
                        "n_rollouts", "successes", "success_rate", "wilson95", "per_checkpoint",
                        "rollouts", "videos", "duration_s"})
_EVAL_LATER_KEYS = frozenset({"milestones", "per_checkpoint_milestones", "imagination_at_rollout",
                              JSON_SEAL})
_ROLLOUT_KEYS = frozenset({"init_seed", "success", "steps", "checkpoint"})
_MILESTONE_KEYS = frozenset({"successes", "rate", "wilson95"})


def _is_int(value, least: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def _is_interval(value, want: tuple[float, float]) -> bool:
    # a recomputed interval (sqrt) may differ in the last bits from another version's
    return (isinstance(value, list) and len(value) == 2
            and all(_number(v) is not None for v in value)
            and all(math.isclose(v, w, rel_tol=1e-9, abs_tol=1e-12) for v, w in zip(value, want)))


def _eval_problem(ev: dict) -> str | None:
    """What is wrong with an eval.json, or None: its seal where it has one (files written
    before the seal are read without), its keys, and every number that follows from its
    rollouts, so that an edited digit or a misspelt key is refused, never reported."""
    from tacimag.evaluation.rollout import summarise_rollouts

    if JSON_SEAL in ev and (problem := seal_problem(ev)):
        return problem
    if unknown := sorted(set(ev) - _EVAL_KEYS - _EVAL_LATER_KEYS):
        return f"unknown key(s) {unknown}"
    if missing := sorted(_EVAL_KEYS - set(ev)):
        return f"missing key(s) {missing}"
    for key in ("run", "task", "tactile"):
        if not isinstance(ev[key], str):
            return f"{key} is not a str"
    checkpoints, inits, seeds = ev["checkpoints"], ev["inits"], ev["init_seeds"]
    if not (isinstance(checkpoints, list) and checkpoints
            and all(isinstance(c, str) for c in checkpoints)
            and len(set(checkpoints)) == len(checkpoints)):
        return "checkpoints is not a list of distinct names"
    if not (_is_int(inits, 1) and isinstance(seeds, list) and all(_is_int(x) for x in seeds)
            and len(set(seeds)) == len(seeds) == inits):
        return f"init_seeds is not a list of inits ({inits!r}) distinct seeds"
    for key in ("n_rollouts", "successes"):
        if not _is_int(ev[key]):
            return f"{key} is not a count"
    if _number(ev["success_rate"]) is None:
        return "success_rate is not a number"
    if _number(ev["duration_s"]) is None or ev["duration_s"] < 0:
        return "duration_s is not a duration"
    if not (isinstance(ev["videos"], list) and all(isinstance(v, str) for v in ev["videos"])):
        return "videos is not a list of paths"

    with_milestones = "milestones" in ev
    if with_milestones != ("per_checkpoint_milestones" in ev):
        return "has only one of milestones and per_checkpoint_milestones"
    milestones = ev.get("milestones", {})
    if not (isinstance(milestones, dict) and all(
            isinstance(m, dict) and set(m) == _MILESTONE_KEYS and _is_int(m["successes"])
            for m in milestones.values())):
        return "milestones is not a dict of {successes, rate, wilson95}"
    rollouts, pairs = ev["rollouts"], set()
    want_keys = _ROLLOUT_KEYS | ({"milestones"} if with_milestones else set())
    if not isinstance(rollouts, list):
        return "rollouts is not a list"
    for i, r in enumerate(rollouts):
        if not (isinstance(r, dict) and set(r) == want_keys):
            return f"rollouts[{i}] does not have the keys {sorted(want_keys)}"
        if not (isinstance(r["success"], bool) and _is_int(r["steps"])
                and r["checkpoint"] in checkpoints and r["init_seed"] in seeds):
            return f"rollouts[{i}] is not a rollout of one of the checkpoints and init_seeds"
        if with_milestones and not (isinstance(r["milestones"], dict)
                                    and set(r["milestones"]) == set(milestones)
                                    and all(isinstance(v, bool)
                                            for v in r["milestones"].values())):
            return f"rollouts[{i}] does not have the milestones {sorted(milestones)}"
        pairs.add((r["checkpoint"], r["init_seed"]))
    n = len(rollouts)
    if not ev["n_rollouts"] == n == len(pairs) == len(checkpoints) * inits:
        return (f"n_rollouts {ev['n_rollouts']} is not the {n} rollouts, one per checkpoint "
                f"and init ({len(checkpoints)} x {inits})")

    # the derived numbers, recomputed as evaluate computes them
    want = summarise_rollouts(rollouts, checkpoints)
    hits = want["successes"]
    if ev["successes"] != hits:
        return f"successes {ev['successes']} is not the {hits} successful rollouts"
    if ev["success_rate"] != want["success_rate"]:
        return f"success_rate {ev['success_rate']!r} is not successes / n_rollouts ({hits}/{n})"
    if not _is_interval(ev["wilson95"], want["wilson95"]):
        return f"wilson95 {ev['wilson95']!r} is not the Wilson interval of {hits}/{n}"
    per = ev["per_checkpoint"]
    if not (isinstance(per, dict) and set(per) == set(checkpoints)):
        return "per_checkpoint does not name each checkpoint"
    for c in checkpoints:
        if per[c] != want["per_checkpoint"][c]:
            return f"per_checkpoint[{c!r}] {per[c]!r} is not its rollouts' success rate"
    for name, m in milestones.items():
        w = want["milestones"][name]
        if (m["successes"] != w["successes"] or m["rate"] != w["rate"]
                or not _is_interval(m["wilson95"], w["wilson95"])):
            return f"milestones[{name!r}] is not what its {w['successes']}/{n} rollouts give"
    per_milestones = ev.get("per_checkpoint_milestones", {})
    if with_milestones and not (isinstance(per_milestones, dict)
                                and set(per_milestones) == set(checkpoints)):
        return "per_checkpoint_milestones does not name each checkpoint"
    for c, got in per_milestones.items():
        if got != want["per_checkpoint_milestones"][c]:
            return f"per_checkpoint_milestones[{c!r}] is not its rollouts' milestone rates"
    return None


def _seed_result(seed: int, seed_dir: Path, ev: dict, warnings: list[str]) -> SeedResult | None:
    problem = _eval_problem(ev)
    if problem:
        warnings.append(f"{seed_dir / 'eval.json'}: {problem}; ignored")
        return None
    videos = [v for v in (_video_path(x, seed_dir) for x in ev["videos"]) if v]
    return SeedResult(
        seed=seed, success_rate=float(ev["success_rate"]), successes=ev["successes"],
        n_rollouts=ev["n_rollouts"], checkpoints=len(ev["checkpoints"]), inits=ev["inits"],
        duration_s=float(ev["duration_s"]), videos=videos,
        milestones={k: m["successes"] for k, m in ev.get("milestones", {}).items()},
        imagination_at_rollout=(ev.get("imagination_at_rollout")
                                if isinstance(ev.get("imagination_at_rollout"), dict) else None))


def read_study(study_dir: str | os.PathLike) -> Study:
    """Everything the report needs from a study folder; missing parts are left out."""
    root = Path(study_dir)
    warnings: list[str] = []
    meta = _read_json(root / "study.json", warnings)
    if meta is None:
        warnings.append(f"{root / 'study.json'}: missing; tasks and configurations are "
                        "taken from the folders found")
        meta = {}
    tasks = [str(t) for t in meta.get("tasks") or []]
    configs = [str(c) for c in meta.get("tactile") or []]
    seeds = [int(s) for s in meta.get("seeds") or [] if isinstance(s, int)]
    if root.is_dir():
        for child in sorted(root.iterdir()):
            if not child.is_dir() or child.name in ("units", "data", "figures"):
                continue
            found = [d for d in child.iterdir() if d.is_dir() and (
                d.name.startswith("imag-") or any(d.glob("seed*/eval.json")))]
            if found and child.name not in tasks:
                tasks.append(child.name)
            configs += [d.name for d in found if not d.name.startswith("imag-")]
    tasks = _ordered(tasks, TASK_LABELS)
    configs = _ordered(configs, CONFIG_ORDER)

    cells: dict[tuple[str, str], Cell] = {}
    for task in tasks:
        for config in configs:
            base = root / task / config
            found = {}
            for d in base.glob("seed*") if base.is_dir() else []:
                m = _SEED_DIR.match(d.name)
                if m and (d / "eval.json").is_file():
                    found[int(m.group(1))] = d
            results = []
            for seed in sorted(found):
                ev = _read_json(found[seed] / "eval.json", warnings)
                r = _seed_result(seed, found[seed], ev, warnings) if ev is not None else None
                if r is not None:
                    results.append(r)
            if results:
                expected = max(len(set(seeds) | {r.seed for r in results}), len(results))
                cells[(task, config)] = Cell(results, expected)

    fidelity, models, students = {}, {}, {}
    for task in tasks:
        for mod in MODALITIES:
            folder = root / task / f"imag-{mod}"
            if (folder / "config.json").is_file():
                models[(task, mod)] = folder
            m = _read_json(folder / "metrics.json", warnings)
            if m is not None and isinstance(m.get("model"), dict):
                fidelity[(task, mod)] = m
            m = _read_json(root / task / f"imag-{mod}-student" / "metrics.json", warnings)
            if m is not None and isinstance(m.get("model"), dict):
                students[(task, mod)] = m

    units = []
    for path in sorted((root / "units").glob("*.json")):
        u = _read_json(path, warnings)
        if u is not None:
            u.setdefault("id", path.stem)
            units.append(u)
    units.sort(key=lambda u: (str(u.get("started") or ""), str(u.get("id"))))
    return Study(root, meta, tasks, configs, seeds, cells, fidelity, models, units, warnings,
                 students)


# --------------------------------------------------------------------------- #
# Tables: one model, rendered to Markdown and HTML
# --------------------------------------------------------------------------- #
@dataclass
class TCell:
    text: str
    bold: bool = False
    kind: str = ""  # "", "missing", "paper", "label"
    sub: str = ""  # secondary text (an interval, a count): smaller, on its own line in HTML


@dataclass
class Table:
    caption: str
    columns: list[str]  # flat labels: the Markdown header and the HTML lower header row
    rows: list[list[TCell]]
    groups: list[tuple[str, int]] | None = None  # HTML upper header row: (label, span)
    notes: list[str] = field(default_factory=list)
    row_kinds: list[str] | None = None  # per row: "", "paper", "sep"
    md_columns: list[str] | None = None
    numeric: bool = True  # right-align the cells that hold numbers


def _pct(x: float | None, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100.0 * x:.{digits}f}"


def _num(x, digits: int = 3) -> str:
    x = _number(x)
    return "n/a" if x is None else f"{x:.{digits}f}"


def _missing(text: str = NOT_RUN) -> TCell:
    return TCell(text, kind="missing")


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table_markdown(t: Table, number: str) -> str:
    cols = t.md_columns or t.columns
    lines = [f"**{number}.** {t.caption}", "", "| " + " | ".join(map(_md_escape, cols)) + " |",
             "|" + "|".join(["---"] * len(cols)) + "|"]
    for row in t.rows:
        cells = []
        for c in row:
            text = _md_escape(c.text)
            if c.bold:
                text = f"**{text}**"
            elif c.kind == "missing":
                text = f"*{text}*"
            if c.sub:
                text += " " + _md_escape(c.sub)
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    if t.notes:
        lines.append("")
        lines += [f"{n}  " for n in t.notes]
    return "\n".join(lines) + "\n"


_NUMERIC = re.compile(r"^[-+−]?\d[\d.,]*( |$|%)")


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def table_html(t: Table, number: str) -> str:
    out = [f'<div class="tablewrap"><table><caption><b>{_e(number)}.</b> {_e(t.caption)}</caption>',
           "<thead>"]
    if t.groups:
        out.append("<tr>" + "".join(
            f'<th colspan="{span}" class="{"grp" if label else ""}">{_e(label)}</th>'
            for label, span in t.groups) + "</tr>")
    out.append("<tr>" + "".join(f"<th>{_e(c)}</th>" for c in t.columns) + "</tr></thead><tbody>")
    for i, row in enumerate(t.rows):
        kind = (t.row_kinds or [""] * len(t.rows))[i]
        out.append(f'<tr class="{kind}">' if kind else "<tr>")
        for j, c in enumerate(row):
            align = ("num" if t.numeric and j and (_NUMERIC.match(c.text) or c.text in ("—", "n/a"))
                     else "")
            cls = " ".join(x for x in (c.kind, "best" if c.bold else "", align) if x)
            text = _e(c.text)
            if c.bold:
                text = f"<strong>{text}</strong>"
            if c.sub:
                text += f'<br><span class="sub">{_e(c.sub)}</span>'
            tag = "th" if j == 0 else "td"
            out.append(f'<{tag} class="{cls}">{text}</{tag}>' if cls else f"<{tag}>{text}</{tag}>")
        out.append("</tr>")
    out.append("</tbody></table>")
    if t.notes:
        out.append('<div class="notes">' + "".join(f"<p>{_e(n)}</p>" for n in t.notes) + "</div>")
    out.append("</div>")
    return "\n".join(out)


# --------------------------------------------------------------------------- #
# 1. Success rates
# --------------------------------------------------------------------------- #
def _groups_present(study: Study) -> list[tuple[str, list[str]]]:
    return [(g, [t for t in study.tasks if t in members]) for g, members in TASK_GROUPS.items()
            if any(t in members for t in study.tasks)]


def _group_mean(study: Study, config: str, tasks: list[str]) -> tuple[float | None, int]:
    values = [study.cells[(t, config)].mean for t in tasks if (t, config) in study.cells]
    return (float(np.mean(values)) if values else None), len(values)


def _paper_group_mean(config: str, tasks: list[str]) -> float | None:
    values = [PAPER_SUCCESS[config][t] for t in tasks if t in PAPER_SUCCESS.get(config, {})]
    return float(np.mean(values)) if values else None


def success_table(study: Study) -> Table:
    groups = _groups_present(study)
    columns = ["Configuration"]
    md_columns = ["Configuration"]
    top = [("", 1)]
    for t in study.tasks:
        top.append((f"{TASK_LABELS.get(t, t)} ({t})", 2))
        columns += ["ours", "paper"]
        md_columns += [f"{t} ours", f"{t} paper"]
    for g, _ in groups:
        top.append((f"{g} avg.", 2))
        columns += ["ours", "paper"]
        md_columns += [f"{g} avg. ours", f"{g} avg. paper"]

    best: dict[str, float] = {}
    for t in study.tasks:
        values = [study.cells[(t, c)].mean for c in study.configs if (t, c) in study.cells]
        if values:
            best[t] = max(values)
    for g, tasks in groups:
        values = [m for c in study.configs if (m := _group_mean(study, c, tasks)[0]) is not None]
        if values:
            best[g] = max(values)

    rows, partial_seeds, partial_tasks = [], False, False
    for config in study.configs:
        row = [TCell(CONFIG_LABELS.get(config, config), kind="label")]
        for t in study.tasks:
            cell = study.cells.get((t, config))
            if cell is None:
                row.append(_missing())
            else:
                ci = cell.wilson
                sub = f"[{_pct(ci[0])}, {_pct(ci[1])}]" if ci is not None else ""
                if len(cell.seeds) < cell.expected_seeds:
                    sub += f" ({len(cell.seeds)}/{cell.expected_seeds} seeds)"
                    partial_seeds = True
                row.append(TCell(_pct(cell.mean), bold=abs(cell.mean - best[t]) < 1e-12,
                                 sub=sub.strip()))
            paper = PAPER_SUCCESS.get(config, {}).get(t)
            row.append(TCell(f"{paper:.1f}", kind="paper") if paper is not None
                       else TCell("—", kind="paper"))
        for g, tasks in groups:
            mean, k = _group_mean(study, config, tasks)
            if mean is None:
                row.append(_missing())
                used = tasks
            else:
                sub = ""
                if k < len(tasks):
                    sub = f"({k}/{len(tasks)} tasks)"
                    partial_tasks = True
                row.append(TCell(_pct(mean), bold=abs(mean - best[g]) < 1e-12, sub=sub))
                used = [t for t in tasks if (t, config) in study.cells]
            paper = _paper_group_mean(config, used)
            row.append(TCell(f"{paper:.1f}", kind="paper") if paper is not None
                       else TCell("—", kind="paper"))
        rows.append(row)
    n_seeds = len(study.seeds) or "all"
    notes = [
        LEGEND,
        f"Ours: mean over seeds ({n_seeds}) of each seed's success rate (each seed: its "
        "evaluated checkpoints x environment initialisations); in brackets the 95% Wilson "
        "score interval of all rollouts of all seeds pooled. Bold: the best configuration "
        "of each column (ours).",
        f"{PAPER}: the paper's Table I (3 seeds x 10 checkpoints x 50 initialisations, IsaacGym / "
        "TacSL); its group averages are over the same tasks as ours. Different simulators and "
        "budgets: compare the trends, not the absolute values. '—': not in the paper.",
    ]
    if partial_seeds:
        notes.append("(k/n seeds): only k of the n seeds have been evaluated.")
    if partial_tasks:
        notes.append("(k/n tasks): the group average covers only the k tasks that were run.")
    if groups:
        notes.append("Task groups (the paper's Fig. 4): " + "; ".join(
            f"{g}: {', '.join(TASK_GROUPS[g])}" for g, _ in groups) + ".")
    return Table("Success rate (%) per configuration and task (the paper's Table I).",
                 columns, rows, groups=top, notes=notes, md_columns=md_columns)


def seed_table(study: Study) -> Table:
    columns = ["Task / configuration", "seeds", "success rate per seed (%)", "pooled successes",
               "Wilson 95% (%)", "checkpoints x inits", "eval time"]
    rows = []
    for t in study.tasks:
        for c in study.configs:
            cell = study.cells.get((t, c))
            label = TCell(f"{t} / {c}", kind="label")
            if cell is None:
                rows.append([label, _missing(), *[_missing("—") for _ in range(5)]])
                continue
            pooled, ci = cell.pooled, cell.wilson
            shapes = sorted({f"{s.checkpoints} x {s.inits}" for s in cell.seeds
                             if s.checkpoints is not None and s.inits is not None})
            dur = [s.duration_s for s in cell.seeds if s.duration_s is not None]
            rows.append([
                label, TCell(", ".join(str(s.seed) for s in cell.seeds)),
                TCell(", ".join(f"s{s.seed}: {_pct(s.success_rate)}" for s in cell.seeds)),
                TCell(f"{pooled[0]} / {pooled[1]}" if pooled else "n/a"),
                TCell(f"[{_pct(ci[0])}, {_pct(ci[1])}]" if ci else "n/a"),
                TCell(", ".join(shapes) or "n/a"),
                TCell(_duration(sum(dur)) if dur else "n/a"),
            ])
    return Table("Policy evaluations per seed.", columns, rows)


def improvements(study: Study) -> dict[str, dict[str, tuple[float | None, float | None, int]]]:
    """group -> config -> (ours, paper, n tasks): mean gain over vision in percentage points.

    Ours over the group's tasks where both the configuration and vision were evaluated; the
    paper's over the same tasks (all the group's tasks of the study when ours has none).
    """
    out = {}
    for g, tasks in _groups_present(study):
        row = {}
        for config in study.configs:
            if config == "vision":
                continue
            both = [t for t in tasks if (t, config) in study.cells and (t, "vision") in study.cells]
            ours = (float(np.mean([100 * (study.cells[(t, config)].mean
                                          - study.cells[(t, "vision")].mean) for t in both]))
                    if both else None)
            used = both or tasks
            paper = None
            if config in PAPER_SUCCESS:
                paper = float(np.mean([PAPER_SUCCESS[config][t] - PAPER_SUCCESS["vision"][t]
                                       for t in used if t in PAPER_SUCCESS[config]] or [np.nan]))
                paper = paper if math.isfinite(paper) else None
            row[config] = (ours, paper, len(both))
        out[g] = row
    return out


def difference_table(study: Study) -> Table:
    """Per task: each configuration's success minus Vision's, pooled over seeds, with
    Newcombe's 95% interval of the difference; plus any task milestones (placed)."""
    from tacimag.evaluation.rollout import newcombe_interval

    rows = []
    for task in study.tasks:
        vision = study.cells.get((task, "vision"))
        base = vision.pooled if vision else None
        for config in study.configs:
            cell = study.cells.get((task, config))
            if cell is None or cell.pooled is None:
                continue
            k, n = cell.pooled
            milestone_counts: dict[str, int] = {}
            for seed in cell.seeds:
                for name, hits in seed.milestones.items():
                    milestone_counts[name] = milestone_counts.get(name, 0) + hits
            extra = ", ".join(f"{name} {_pct(hits / n)}%" for name, hits in
                              milestone_counts.items()) or "—"
            if config == "vision" or base is None:
                diff = TCell("—")
                verdict = TCell("—")
            else:
                low, high = newcombe_interval(k, n, *base)
                d = k / n - base[0] / base[1]
                diff = TCell(f"{100 * d:+.1f}", sub=f"[{100 * low:+.1f}, {100 * high:+.1f}]")
                verdict = TCell("yes" if low > 0 or high < 0 else "no")
            rows.append([TCell(TASK_LABELS.get(task, task), kind="label"),
                         TCell(CONFIG_LABELS.get(config, config), kind="label"),
                         TCell(f"{_pct(k / n)}", sub=f"{k}/{n}"), TCell(extra), diff, verdict])
    return Table("Success per task and configuration, and its difference from Vision "
                 "(percentage points) with Newcombe's 95% interval of the difference.",
                 ["Task", "Configuration", "Success %", "Milestones", "− Vision (pts)",
                  "Interval excludes 0"], rows,
                 notes=["Pooled over seeds, checkpoints and initial states; every "
                        "configuration of a task is rolled out from the same initial states. "
                        "Milestones are partial successes (sorting: 'placed' = the ball in "
                        "either bowl, the motion without the decision; bulb: 'home' = "
                        "screwed home at some step, 'cracked' = turned on past home until "
                        "the glass cracked)."])


def improvement_table(study: Study, gains: dict) -> Table:
    columns = ["Configuration"]
    top = [("", 1)]
    for g in gains:
        columns += ["ours", "paper"]
        top.append((g, 2))
    rows = []
    for config in [c for c in study.configs if c != "vision"]:
        row = [TCell(CONFIG_LABELS.get(config, config), kind="label")]
        for g in gains:
            ours, paper, _ = gains[g].get(config, (None, None, 0))
            row.append(TCell(f"{ours:+.1f}") if ours is not None else _missing())
            row.append(TCell(f"{paper:+.1f}", kind="paper") if paper is not None
                       else TCell("—", kind="paper"))
        rows.append(row)
    md_columns = ["Configuration"] + [f"{g} {w}" for g in gains for w in ("ours", "paper")]
    return Table("Improvement over Vision (success-rate points) per task group "
                 "(the paper's Fig. 4).", columns, rows, groups=top, md_columns=md_columns,
                 notes=[LEGEND, "Mean over the group's tasks of (configuration − Vision); "
                        "ours only where both were evaluated, the paper's over the same tasks."])


def improvement_figure(study: Study, gains: dict, path: Path) -> Path | None:
    """Grouped bar chart of :func:`improvements` (ours solid, the paper's hatched)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    groups = [g for g, row in gains.items() if any(v[0] is not None for v in row.values())]
    if not groups:
        return None
    configs = [c for c in study.configs if c != "vision"
               and any(gains[g].get(c, (None,))[0] is not None for g in groups)]
    palette = {"rgb_real": "#2b6cb0", "rgb_imag": "#90cdf4", "ff_real": "#c53030",
               "ff_imag": "#feb2b2"}
    fallback = ["#2f855a", "#9ae6b4", "#6b46c1", "#d6bcfa", "#b7791f"]
    colors = {c: palette.get(c) or fallback[i % len(fallback)] for i, c in enumerate(configs)}
    fig = Figure(figsize=(max(5.5, 2.6 * len(groups) + 1.5), 3.8), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, 2 * len(configs))
    for gi, g in enumerate(groups):
        for ci, c in enumerate(configs):
            ours, paper, n = gains[g].get(c, (None, None, 0))
            x0 = gi + (2 * ci - len(configs)) * width + width / 2
            if ours is not None:
                b = ax.bar(x0, ours, width, color=colors[c], edgecolor="#333", linewidth=0.6)
                ax.bar_label(b, labels=[f"{ours:+.1f}"], fontsize=7, padding=2)
            if paper is not None:
                b = ax.bar(x0 + width, paper, width, color="white", edgecolor=colors[c],
                           hatch="////", linewidth=1.0)
                ax.bar_label(b, labels=[f"{paper:+.1f}"], fontsize=7, padding=2, color="#555")
    ax.axhline(0, color="#333", linewidth=0.8)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([f"{g}\n({', '.join(t for t in TASK_GROUPS[g] if t in study.tasks)})"
                        for g in groups], fontsize=8)
    ax.set_ylabel("improvement over Vision (points)", fontsize=8)
    ax.tick_params(axis="y", labelsize=8)
    ax.margins(y=0.2)
    ax.set_title("Success-rate improvement over Vision", fontsize=10)
    handles = [Patch(facecolor=colors[c], edgecolor="#333", label=CONFIG_LABELS.get(c, c))
               for c in configs]
    handles += [Patch(facecolor="white", edgecolor="#333", hatch="////", label=PAPER),
                Patch(facecolor="#bbb", edgecolor="#333", label=OURS)]
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              frameon=False)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# --------------------------------------------------------------------------- #
# 2. Imagination fidelity
# --------------------------------------------------------------------------- #
class _Footnotes:
    def __init__(self):
        self.reasons: list[str] = []

    def mark(self, reason: str) -> str:
        if reason not in self.reasons:
            self.reasons.append(reason)
        return f"[{chr(ord('a') + self.reasons.index(reason))}]"

    def notes(self, what: str) -> list[str]:
        return [f"[{chr(ord('a') + i)}] {what}: {r}" for i, r in enumerate(self.reasons)]


def _lpips_cell(metrics: dict, row: dict, marks: _Footnotes) -> TCell:
    lp = metrics.get("lpips") or {}
    if lp.get("computed") and _number(row.get("lpips")) is not None:
        return TCell(_num(row["lpips"]))
    return TCell(f"not computed {marks.mark(str(lp.get('reason') or 'unknown'))}", kind="missing")


def _model_status(study: Study, task: str, mod: str) -> str:
    if (task, mod) in study.models:
        return "not run (model trained, fidelity not evaluated)"
    return NOT_RUN


def fidelity_summary_table(study: Study) -> Table:
    marks = _Footnotes()
    columns = ["Task", "ours", "paper", "ours", "paper", "ours", "paper"]
    md_columns = ["Task", "TacFF cos ↑ ours", "TacFF cos ↑ paper", "TacRGB SSIM ↑ ours",
                  "TacRGB SSIM ↑ paper", "TacRGB LPIPS ↓ ours", "TacRGB LPIPS ↓ paper"]
    top = [("", 1), ("TacFF cosine ↑", 2), ("TacRGB SSIM ↑", 2), ("TacRGB LPIPS ↓", 2)]
    rows, kinds = [], []
    ours_values: dict[str, list[float]] = {"cos": [], "ssim": [], "lpips": []}
    for t in study.tasks:
        paper = PAPER_FIDELITY.get(t)
        row = [TCell(f"{TASK_LABELS.get(t, t)} ({t})", kind="label")]
        ff = study.fidelity.get((t, "tacff"))
        if ff is not None:
            v = _number(ff["model"].get("force_cosine"))
            row.append(TCell(_num(v)))
            if v is not None:
                ours_values["cos"].append(v)
        else:
            row.append(_missing())
        row.append(TCell(f"{paper[0]:.3f}" if paper else "—", kind="paper"))
        rgb = study.fidelity.get((t, "tacrgb"))
        if rgb is not None:
            v = _number(rgb["model"].get("ssim"))
            row.append(TCell(_num(v, 3)))
            if v is not None:
                ours_values["ssim"].append(v)
        else:
            row.append(_missing())
        row.append(TCell(f"{paper[1]:.3f}" if paper else "—", kind="paper"))
        if rgb is not None:
            c = _lpips_cell(rgb, rgb["model"], marks)
            row.append(c)
            if c.kind != "missing":
                ours_values["lpips"].append(float(rgb["model"]["lpips"]))
        else:
            row.append(_missing())
        row.append(TCell(f"{paper[2]:.3f}" if paper else "—", kind="paper"))
        rows.append(row)
        kinds.append("")
    avg = [TCell("Average", kind="label")]
    n = len(study.tasks)
    for key, ref in zip(("cos", "ssim", "lpips"), PAPER_FIDELITY_AVERAGE):
        vals = ours_values[key]
        if vals:
            avg.append(TCell(f"{np.mean(vals):.3f}",
                             sub=f"({len(vals)}/{n} tasks)" if len(vals) < n else ""))
        else:
            avg.append(_missing("n/a"))
        avg.append(TCell(f"{ref:.3f}", kind="paper"))
    rows.append(avg)
    kinds.append("total")
    notes = [LEGEND,
             "Ours: the imagination model on the held-out (validation) episodes of the task's "
             "dataset, from the model folder's metrics.json (tacimag eval-imagination). TacFF "
             "cosine: mean per-cell force-direction cosine over the real contact cells; SSIM "
             "over the whole image; LPIPS v0.1 with AlexNet (the lpips package's linear "
             "layers; weights from tacimag fetch-weights lpips), TacRGB only.",
             f"{PAPER}: the paper's Table III; its average is over its six tasks."]
    notes += marks.notes("LPIPS not computed")
    return Table("Imagination fidelity per task (the paper's Table III).", columns, rows,
                 groups=top, notes=notes, row_kinds=kinds, md_columns=md_columns)


_FF_ROWS = (("model", "TacImag model (ours)"), ("baseline_zero", "baseline: zero force"),
            ("baseline_train_mean", "baseline: training mean"),
            ("baseline_nn", "baseline: nearest neighbour"))
_RGB_ROWS = (("model", "TacImag model (ours)"), ("baseline_background", "baseline: background"),
             ("baseline_train_mean", "baseline: training mean"),
             ("baseline_nn", "baseline: nearest neighbour"))


def _fidelity_rows(m: dict, names) -> list[tuple[str, str, dict]]:
    """(key, label, metrics) over all frames, then over contact frames only."""
    out = [(key, label, m[key]) for key, label in names if isinstance(m.get(key), dict)]
    contact = m.get("contact")
    if isinstance(contact, dict):
        n = contact.get("n_frames", "?")
        found = {"model": contact.get("model"), **(contact.get("baselines") or {})}
        for key, label in names:
            if isinstance(found.get(key), dict):
                out.append((key, f"{label}, contact frames ({n})", found[key]))
    return out


def _eval_note(t: str, mod: str, m: dict, who: str = "") -> str:
    eps = m.get("episodes")
    return (f"{t} {MODALITY_LABELS[mod]}{who}: {m.get('split', '?')} split, "
            f"{m.get('n_frames', '?')} frames from "
            f"{len(eps) if isinstance(eps, list) else '?'} episode(s), model step "
            f"{m.get('model_step', '?')}, {m.get('num_inference_steps', '?')} DDIM steps.")


def _fidelity_cells(mod: str, m: dict, r: dict, marks: _Footnotes) -> list[TCell]:
    """One predictor's cells (``r``, a part of metrics.json ``m``) in the detail table."""
    if mod == "tacff":
        return [TCell(_num(r.get("force_cosine"))), TCell(_num(r.get("mae_n"), 4)),
                TCell(_num(r.get("total_normal_mae_n"), 4)), TCell(_num(r.get("contact_accuracy")))]
    n_contact = r.get("contact_ssim_n_frames")
    cs = _num(r.get("contact_ssim"), 3)
    if isinstance(n_contact, int):
        cs += f" ({n_contact} fr.)"
    return [TCell(_num(r.get("ssim"))), TCell(cs), TCell(_num(r.get("psnr_db"), 2)),
            _lpips_cell(m, r, marks)]


def fidelity_detail_table(study: Study, mod: str) -> Table:
    marks = _Footnotes()
    if mod == "tacff":
        columns = ["Task / predictor", "force cosine ↑", "MAE (N) ↓", "total normal MAE (N) ↓",
                   "contact accuracy ↑"]
        names = _FF_ROWS
    else:
        columns = ["Task / predictor", "SSIM ↑", "contact SSIM ↑", "PSNR (dB) ↑", "LPIPS ↓"]
        names = _RGB_ROWS
    rows, kinds, notes = [], [], []
    for t in study.tasks:
        m = study.fidelity.get((t, mod))
        paper = PAPER_FIDELITY.get(t)
        if m is None:
            rows.append([TCell(f"{t}", kind="label"), _missing(_model_status(study, t, mod)),
                         *[_missing("—") for _ in range(len(columns) - 2)]])
            kinds.append("")
        else:
            notes.append(_eval_note(t, mod, m))
            for key, label, r in _fidelity_rows(m, names):
                rows.append([TCell(f"{t} / {label}", kind="label"),
                             *_fidelity_cells(mod, m, r, marks)])
                kinds.append("model" if key == "model" else "")
        student = study.student_fidelity.get((t, mod))
        if student is not None:
            notes.append(_eval_note(t, mod, student, who=", student"))
            name = (f"its {student.get('num_inference_steps', '?')}-step student "
                    "(ours, read by the policies)")
            for _key, label, r in _fidelity_rows(student, (("model", name),)):
                rows.append([TCell(f"{t} / {label}", kind="label"),
                             *_fidelity_cells(mod, student, r, marks)])
                kinds.append("model")
        if paper is not None:
            if mod == "tacff":
                cells = [TCell(f"{paper[0]:.3f}", kind="paper"), *[TCell("—", kind="paper")] * 3]
            else:
                cells = [TCell(f"{paper[1]:.3f}", kind="paper"), TCell("—", kind="paper"),
                         TCell("—", kind="paper"), TCell(f"{paper[2]:.3f}", kind="paper")]
            rows.append([TCell(f"{t} / {PAPER}", kind="label"), *cells])
            kinds.append("paper")
    if mod == "tacff":
        notes.append("Baselines: an all-zero force field, the training-set mean field, and "
                     "the nearest neighbour (the real field of the training frame whose camera "
                     "image and proprioception are nearest). Contact frames: those whose real "
                     "total normal force exceeds 0.05 N. "
                     "MAE over cells and the channels [normal, shear x, shear y]; contact "
                     "accuracy: imagined vs real contact state (total normal force > 0.05 N).")
    else:
        notes.append("Baselines: the no-contact background image, the training-set mean "
                     "image and the nearest neighbour (the real image of the training frame "
                     "whose camera image and proprioception are nearest). Contact SSIM: SSIM "
                     "over the real frame's contact region (and the "
                     "number of frames that have one).")
    notes += marks.notes("LPIPS not computed")
    return Table(f"{MODALITY_LABELS[mod]} imagination fidelity against the baselines "
                 "(held-out episodes).", columns, rows, notes=notes, row_kinds=kinds)


def uncertainty_table(study: Study) -> Table | None:
    """The ``uncertainty`` fields of the metrics.json files that have them (K >= 2
    samples per frame), one row per task and modality; None when none has."""
    rows = []
    for t in study.tasks:
        for mod in MODALITIES:
            unc = (study.fidelity.get((t, mod)) or {}).get("uncertainty")
            if not isinstance(unc, dict):
                continue
            contact = unc.get("contact") or {}
            se = unc.get("spread_error") or {}
            if contact.get("computed"):
                ece = TCell(_num(contact.get("ece")), sub=f"({contact.get('n_bins', '?')} bins)")
                brier = TCell(_num(contact.get("brier")))
            else:
                ece, brier = _missing("n/a"), _missing("n/a")
            contact_rho = (TCell(_num(se.get("spearman_contact_frames")))
                           if "spearman_contact_frames" in se else _missing("n/a"))
            rows.append([TCell(f"{t} / {MODALITY_LABELS[mod]}", kind="label"),
                         TCell(str(unc.get("samples", "?"))), ece, brier,
                         TCell(_num(se.get("spearman"))), contact_rho])
    if not rows:
        return None
    from tacimag.imagination.metrics import CONTACT_ECE_TARGET, SPREAD_ERROR_RHO_TARGET

    notes = ["K imagined samples per held-out frame (tacimag eval-imagination --samples K). "
             "Contact probability: the fraction of the K samples whose total normal force "
             "exceeds the contact threshold (0.05 N), against the real contact state; ECE over "
             "equal-width bins. Spread: the per-frame standard deviation over the samples; "
             "error: the per-frame MAE of the sample mean; Spearman rank correlation of the two.",
             f"Targets (issue 13): contact ECE <= {CONTACT_ECE_TARGET:g}, spread-error "
             f"Spearman >= {SPREAD_ERROR_RHO_TARGET:g}."]
    return Table("Imagination uncertainty (held-out episodes).",
                 ["Task / modality", "samples K", "contact ECE ↓", "contact Brier ↓",
                  "spread-error Spearman ↑", "Spearman, contact frames ↑"], rows, notes=notes)


def rollout_fidelity_table(study: Study) -> Table | None:
    """TacFF imagination on the policies' own rollouts beside the held-out episodes';
    None when no evaluation scored it (``eval.json["imagination_at_rollout"]``)."""
    metrics = (("force_cosine", "force cosine ↑", 3), ("mae_n", "MAE (N) ↓", 4),
               ("total_normal_mae_n", "total normal MAE (N) ↓", 3),
               ("contact_accuracy", "contact accuracy ↑", 3))
    rows = []
    for t in study.tasks:
        cell = study.cells.get((t, IMAGINED_CONFIG["tacff"]))
        scored = [s.imagination_at_rollout for s in (cell.seeds if cell else [])
                  if s.imagination_at_rollout and s.imagination_at_rollout.get("n_frames")]
        if not scored:
            continue
        frames = sum(x["n_frames"] for x in scored)
        rollout_values = [sum(x[k] * x["n_frames"] for x in scored) / frames
                          if all(_number(x.get(k)) is not None for x in scored) else None
                          for k, _, _ in metrics]
        rows.append([TCell(f"{t}: policy rollouts", kind="label"),
                     TCell(f"{frames} ({len(scored)} seed(s))"),
                     *[TCell(_num(v, d)) for v, (_, _, d) in zip(rollout_values, metrics)]])
        fidelity = study.fidelity.get((t, "tacff")) or {}
        held_out = fidelity.get("model")
        if isinstance(held_out, dict):
            rows.append([TCell(f"{t}: held-out expert episodes", kind="label"),
                         TCell(str(fidelity.get("n_frames", "?"))),
                         *[TCell(_num(held_out.get(k), d)) for k, _, d in metrics]])
    if not rows:
        return None
    notes = ["Policy rollouts: at every query of the ff_imag policy's evaluation rollouts, its "
             "imagined frame against the simulator's sensor at that frame (tacimag evaluate), "
             "frames pooled over seeds. Held-out: tacimag eval-imagination on the expert's "
             "held-out episodes. A policy visits states the expert does not (it presses "
             "harder, winds the controller's target up)."]
    return Table("TacFF imagination where the policy drives (closed loop) and on held-out "
                 "demonstrations.", ["Where", "frames", *[label for _, label, _ in metrics]],
                 rows, notes=notes)


# --------------------------------------------------------------------------- #
# 4. Real vs imagined strips
# --------------------------------------------------------------------------- #
def _ff_scale(fields: np.ndarray) -> float:
    fields = np.nan_to_num(np.asarray(fields, np.float32))
    normal = float(fields[..., 0].max(initial=0.0))
    shear = float(np.sqrt(fields[..., 1] ** 2 + fields[..., 2] ** 2).max(initial=0.0))
    return max(normal, shear, 1e-6)


def _store_for(study: Study, task: str, meta: dict):
    from tacimag.data import EpisodeStore

    candidates = [study.root / "data" / f"{task}.zarr"]
    path = (meta.get("data") or {}).get("path")
    if path:
        candidates.append(Path(path))
    errors = []
    for c in candidates:
        if c.exists():
            try:
                return EpisodeStore.open(str(c))
            except Exception as exc:  # noqa: BLE001 - a broken store is reported, not raised
                errors.append(f"{c}: {exc}")
    raise FileNotFoundError("; ".join(errors) or f"no dataset ({', '.join(map(str, candidates))})")


def strip_figure(study: Study, task: str, mod: str, out: Path) -> tuple[Path, str]:
    """Camera, real and imagined tactile at ~8 evenly spaced steps of a held-out episode."""
    import torch
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from tacimag.evaluation.video import force_field_image
    from tacimag.imagination.pretrained import load_pretrained, read_model_config

    folder = study.models[(task, mod)]
    meta = read_model_config(folder)
    model = load_pretrained(folder)
    store = _store_for(study, task, meta)
    val = [int(v) for v in (meta.get("data") or {}).get("val_episodes") or []
           if isinstance(v, int) and 0 <= v < len(store)]
    episode = val[0] if val else 0
    which = "validation" if val else "first (no validation split recorded)"
    keys = list(dict.fromkeys([*model.required_keys, model.spec.target_key]))
    ep = store.episode(episode, keys=keys)
    length = len(ep[model.spec.target_key])
    steps = np.unique(np.linspace(0, length - 1, min(STRIP_FRAMES, length)).round().astype(int))
    batch = {k: np.asarray(ep[k][steps]) for k in model.required_keys}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a few frames; leave the other cores to whatever else runs
    try:
        imagined = model.imagine(batch, generator=torch.Generator().manual_seed(0))
    finally:
        torch.set_num_threads(threads)
    real = np.asarray(ep[model.spec.target_key][steps])
    camera = np.asarray(ep[model.spec.camera_key][steps])

    if mod == "tacff":
        scale = _ff_scale(real)
        h = STRIP_PANEL_HEIGHT
        w = int(round(h * real.shape[2] / real.shape[1]))
        rows = [[force_field_image(x, h, w, max_force=scale) for x in real],
                [force_field_image(x, h, w, max_force=scale) for x in imagined]]
        detail = f"heat map: normal force (0 to {scale:.3g} N, shared), arrows: shear"
    else:
        rows = [list(real), list(imagined)]
        detail = "TacRGB images as they are"
    rows = [list(camera)] + rows
    labels = [f"camera ({model.spec.camera_key})", f"real {MODALITY_LABELS[mod]}",
              f"imagined {MODALITY_LABELS[mod]}"]
    aspect = rows[1][0].shape[1] / rows[1][0].shape[0]
    n = len(steps)
    panel = 1.15  # inches per panel row
    fig = Figure(figsize=(0.6 + panel * aspect * n, panel * 3 + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, n, squeeze=False)
    for r in range(3):
        for c in range(n):
            ax = axes[r][c]
            ax.imshow(rows[r][c], interpolation="nearest" if mod == "tacff" else "antialiased")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {steps[c]}", fontsize=9)
            if c == 0:
                ax.set_ylabel(labels[r], fontsize=8.5)
    fig.suptitle(f"{TASK_LABELS.get(task, task)} ({task}), {MODALITY_LABELS[mod]}: episode "
                 f"{episode} ({which}), imagined with torch.Generator seed 0", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    caption = (f"{TASK_LABELS.get(task, task)}, {MODALITY_LABELS[mod]}: episode {episode} "
               f"({which}, {length} steps), {n} evenly spaced steps; top: the camera image the "
               f"model sees, middle: the real tactile signal, bottom: imagined ({detail}).")
    return out, caption


# --------------------------------------------------------------------------- #
# 5. Videos
# --------------------------------------------------------------------------- #
def _read_frames(path: Path, every: int = 1) -> tuple[list[np.ndarray], float]:
    import imageio.v2 as iio2

    reader = iio2.get_reader(str(path), format="FFMPEG")
    try:
        fps = float(reader.get_meta_data().get("fps") or 20.0)
        frames = [np.asarray(f) for i, f in enumerate(reader) if i % every == 0]
    finally:
        reader.close()
    return frames, fps / every


def _resize_frames(frames: list[np.ndarray], max_width: int) -> list[np.ndarray]:
    import cv2

    h, w = frames[0].shape[:2]
    if w <= max_width:
        return frames
    size = (max_width - max_width % 2, int(round(h * max_width / w / 2)) * 2)
    return [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]


def shrink_video(path: Path, max_bytes: int) -> tuple[str, bytes, str]:
    """(mime type, data, note) of a rollout video no bigger than ``max_bytes`` if possible.

    A file that fits is returned as it is; otherwise it is re-encoded smaller (H.264 at
    half the frame rate and at most 480, then 320 px wide), then as an animated GIF (every
    third frame, 240 px wide). Returns the smallest attempt (the caller checks the size).
    """
    from tacimag.evaluation.video import write_frames

    raw = path.read_bytes()
    if len(raw) <= max_bytes:
        return "video/mp4", raw, ""
    best = ("video/mp4", raw, "")
    with tempfile.TemporaryDirectory(prefix="tacimag-report-") as tmp:
        attempts = [(".mp4", 2, 480), (".mp4", 2, 320), (".gif", 3, 240)]
        for suffix, every, width in attempts:
            try:
                frames, fps = _read_frames(path, every)
                frames = _resize_frames(frames, width)
                out = write_frames(frames, Path(tmp) / f"small{width}{suffix}",
                                   fps=max(1, int(round(fps))), overwrite=True)
                data = out.read_bytes()
            except Exception:  # noqa: BLE001 - try the next, smaller format
                continue
            mime = "video/mp4" if suffix == ".mp4" else "image/gif"
            note = (f"re-encoded from {len(raw) / 1e6:.1f} MB: {width} px wide, every "
                    f"{every}{'nd' if every == 2 else 'rd'} frame"
                    + (", animated GIF" if suffix == ".gif" else ""))
            if len(data) < len(best[1]):
                best = (mime, data, note)
            if len(data) <= max_bytes:
                return mime, data, note
    return best


def pick_videos(study: Study, per_config: int) -> list[tuple[str, str, int, Path]]:
    """(task, config, seed, file): up to ``per_config`` per task and configuration."""
    out = []
    for t in study.tasks:
        for c in study.configs:
            cell = study.cells.get((t, c))
            if cell is None:
                continue
            chosen = [(s.seed, v) for s in cell.seeds for v in s.videos][:per_config]
            out += [(t, c, seed, v) for seed, v in chosen]
    return out


# --------------------------------------------------------------------------- #
# 6. What was run
# --------------------------------------------------------------------------- #
def _duration(seconds) -> str:
    s = _number(seconds)
    if s is None:
        return "n/a"
    if s < 60:
        return f"{s:.1f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


def _parse_time(value) -> datetime | None:
    if not isinstance(value, str) or not value:
        return None
    try:
        return datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        return None


def _flatten(d, prefix: str = "") -> list[tuple[str, str]]:
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                out += _flatten(v, key)
            else:
                out.append((key, v if isinstance(v, str) else json.dumps(v)))
    return out


def run_tables(study: Study) -> list[Table]:
    m = study.meta
    started, finished = _parse_time(m.get("started")), _parse_time(m.get("finished"))
    wall = "n/a"
    if started and finished:
        try:
            wall = _duration((finished - started).total_seconds())
        except TypeError:  # one with a time zone, one without
            wall = "n/a"
    unit_total = sum(_number(u.get("duration_s")) or 0.0 for u in study.units)

    def listing(v) -> str:
        return ", ".join(map(str, v)) if isinstance(v, list) and v else "n/a"

    overview = [
        ("study folder", str(study.root.resolve())),
        ("preset", str(m.get("preset", "n/a"))),
        ("tasks", listing(m.get("tasks")) if m.get("tasks") else listing(study.tasks)),
        ("configurations", listing(m.get("tactile")) if m.get("tactile")
         else listing(study.configs)),
        ("seeds", listing(m.get("seeds"))),
        ("machine", str(m.get("machine") or "n/a")),
        ("started", str(m.get("started") or "n/a")),
        ("finished", str(m.get("finished") or "not finished (still running, or stopped)")),
        ("wall time (started to finished)", wall),
        ("finished units", f"{len(study.units)}, {_duration(unit_total)} in total"),
    ]
    tables = [Table("Study.", ["Field", "Value"],
                    [[TCell(k, kind="label"), TCell(v)] for k, v in overview], numeric=False)]
    versions = m.get("versions") if isinstance(m.get("versions"), dict) else {}
    settings = _flatten(m.get("settings") if isinstance(m.get("settings"), dict) else {})
    tables.append(Table("Versions.", ["Package", "Version"],
                        [[TCell(str(k), kind="label"), TCell(str(v))] for k, v in versions.items()]
                        or [[TCell("n/a", kind="label"), _missing("not recorded")]],
                        numeric=False))
    tables.append(Table("Settings (study.json).", ["Setting", "Value"],
                        [[TCell(k, kind="label"), TCell(v)] for k, v in settings]
                        or [[TCell("n/a", kind="label"), _missing("not recorded")]],
                        numeric=False))
    by_kind: dict[str, list[float]] = {}
    rows, kinds = [], []
    for u in study.units:
        kind = str(u.get("kind", "?"))
        d = _number(u.get("duration_s"))
        by_kind.setdefault(kind, []).append(d or 0.0)
        cmd = u.get("command")
        cmd = " ".join(map(str, cmd)) if isinstance(cmd, list) else str(cmd or "")
        rows.append([TCell(str(u.get("id")), kind="label"), TCell(kind), TCell(_duration(d)),
                     TCell(str(u.get("started") or "n/a")), TCell(str(u.get("finished") or "n/a")),
                     TCell(cmd)])
        kinds.append("")
    for kind, values in by_kind.items():
        rows.append([TCell(f"total: {kind}", kind="label"), TCell(f"{len(values)} unit(s)"),
                     TCell(_duration(sum(values))), TCell(""), TCell(""), TCell("")])
        kinds.append("total")
    rows.append([TCell("total", kind="label"), TCell(f"{len(study.units)} unit(s)"),
                 TCell(_duration(unit_total)), TCell(""), TCell(""), TCell("")])
    kinds.append("total")
    tables.append(Table("Finished units of work (units/*.json) and their durations.",
                        ["Unit", "kind", "duration", "started", "finished", "command"], rows,
                        row_kinds=kinds))
    return tables


# --------------------------------------------------------------------------- #
# Assembling the report
# --------------------------------------------------------------------------- #
@dataclass
class FigureBlock:
    path: Path
    caption: str


@dataclass
class Section:
    anchor: str
    title: str
    # Table | FigureBlock | ("h3" | "text", str) | ("videos", picks, per_config)
    blocks: list = field(default_factory=list)


def _data_uri(mime: str, data: bytes) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


_CSS = """
:root { --ink:#1a202c; --muted:#718096; --line:#e2e8f0; --accent:#2b6cb0; --paper:#6b46c1; }
* { box-sizing: border-box; }
body { margin:0; font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans",
  "Liberation Sans", Arial, sans-serif; color:var(--ink); background:#f7fafc; line-height:1.45; }
main { max-width: 1240px; margin: 0 auto; padding: 24px 32px 64px; background:#fff;
  box-shadow: 0 0 0 1px var(--line); min-height: 100vh; }
h1 { font-size: 1.7em; margin: 0 0 4px; }
h2 { font-size: 1.25em; margin: 36px 0 10px; padding-bottom: 4px;
  border-bottom: 2px solid var(--line); }
h3 { font-size: 1.05em; margin: 22px 0 8px; }
.subtitle { color: var(--muted); margin: 0 0 14px; }
nav { background:#edf2f7; border-radius:6px; padding:8px 14px; font-size:0.92em; }
nav a { color: var(--accent); text-decoration:none; margin-right:14px; }
.legend span { display:inline-block; margin-right:16px; font-size:0.88em; }
.swatch { display:inline-block; width:11px; height:11px; border-radius:2px;
  vertical-align:-1px; margin-right:4px; }
.tablewrap { overflow-x:auto; margin: 10px 0 18px; }
table { border-collapse: collapse; font-size: 0.86em; min-width: 40%; }
caption { caption-side: top; text-align:left; padding: 4px 0 8px; font-size:1.02em;
  white-space: nowrap; }
th, td { border: 1px solid var(--line); padding: 4px 8px; vertical-align: top; }
thead th { background:#edf2f7; font-weight:600; text-align:center; }
thead th.grp { background:#e2e8f0; }
tbody th { text-align:left; font-weight:500; white-space:nowrap; background:#fafcfe; }
.sub { font-size: 0.85em; color: #4a5568; }
td.num { text-align: right; white-space: nowrap; font-variant-numeric: tabular-nums; }
tbody tr:nth-child(even) td { background:#fbfdff; }
td.best { background:#fefcbf !important; }
td.missing { color: var(--muted); font-style: italic; text-align: center; }
td.paper { color: var(--paper); background:#faf5ff !important; }
tr.paper th { color: var(--paper); }
tr.total th, tr.total td { border-top: 2px solid #a0aec0; font-weight:600; }
tr.model th { font-weight:600; }
.notes { color: var(--muted); font-size: 0.82em; max-width: 1100px; }
.notes p { margin: 2px 0; }
figure { margin: 12px 0 22px; }
figure img { max-width: 100%; height: auto; border:1px solid var(--line); border-radius:4px;
  image-rendering: auto; }
figcaption { color: #4a5568; font-size: 0.86em; margin-top: 4px; max-width: 1100px; }
.videos { display:flex; flex-wrap:wrap; gap:14px; }
.videos figure { margin:0; flex: 0 1 560px; }
.videos video, .videos img { width:100%; border-radius:4px; background:#000; }
.warn { background:#fffaf0; border-left:4px solid #dd6b20; padding:6px 12px; font-size:0.88em; }
p.text { max-width: 1100px; }
footer { color: var(--muted); font-size: 0.8em; margin-top: 40px; }
"""

# Sets data-images-loaded / data-images-total / data-videos-loaded / data-videos-total on
# <body> once the page has loaded (lets a headless browser check that everything decoded).
_SCRIPT = """
(function () {
  function count() {
    var imgs = Array.prototype.slice.call(document.images);
    var vids = Array.prototype.slice.call(document.querySelectorAll('video'));
    var b = document.body.dataset;
    b.imagesTotal = imgs.length;
    b.imagesLoaded = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
    b.videosTotal = vids.length;
    b.videosLoaded = vids.filter(function (v) {
      return v.readyState >= 1 && v.videoWidth > 0;
    }).length;
  }
  window.addEventListener('load', count);
  document.querySelectorAll('video').forEach(function (v) {
    v.addEventListener('loadeddata', count);
    v.addEventListener('loadedmetadata', count);
  });
})();
"""


def _rel(study: Study, path: Path) -> str:
    try:
        return Path(os.path.relpath(path, study.root)).as_posix()
    except ValueError:
        return str(path)


def _build_sections(study: Study, *, videos_per_config: int) -> tuple[list[Section], list[Path]]:
    figures_dir = study.root / "figures"
    written: list[Path] = []
    sections = []

    # 1. success
    s1 = Section("success", "1. Success rates")
    if study.tasks and study.configs:
        s1.blocks.append(success_table(study))
        s1.blocks.append(seed_table(study))
    else:
        s1.blocks.append(("text", "No tasks or configurations found: nothing has been run."))
    sections.append(s1)

    # 2. fidelity
    s2 = Section("fidelity", "2. Imagination fidelity")
    if study.tasks:
        s2.blocks.append(fidelity_summary_table(study))
        expected = {mod for mod in MODALITIES if IMAGINED_CONFIG[mod] in study.configs}
        expected |= {mod for (_, mod) in list(study.fidelity) + list(study.models)}
        for mod in MODALITIES:
            if mod in expected:
                s2.blocks.append(fidelity_detail_table(study, mod))
        calibration = uncertainty_table(study)
        if calibration is not None:
            s2.blocks.append(calibration)
        closed_loop = rollout_fidelity_table(study)
        if closed_loop is not None:
            s2.blocks.append(closed_loop)
    else:
        s2.blocks.append(("text", "No tasks: no imagination models."))
    sections.append(s2)

    # 3. improvement
    s3 = Section("improvement", "3. Improvement over Vision")
    gains = improvements(study)
    path = None
    if any(cell.pooled for cell in study.cells.values()):
        s3.blocks.append(difference_table(study))
    if gains and any(v[0] is not None for row in gains.values() for v in row.values()):
        s3.blocks.append(improvement_table(study, gains))
        try:
            path = improvement_figure(study, gains, figures_dir / "improvement.png")
        except Exception as exc:  # noqa: BLE001 - a figure failure must not lose the report
            study.warnings.append(f"improvement figure: {exc.__class__.__name__}: {exc}")
    if path is not None:
        written.append(path)
        s3.blocks.append(FigureBlock(path, "Mean success-rate improvement over Vision, in points, "
                                 "per task group (the paper's Fig. 4). Solid: ours (tacimag "
                                 "sim); hatched: the paper's (ManiFeel/IsaacGym) over the same "
                                 "tasks. Groups without data are left out."))
    else:
        s3.blocks.append(("text", "Not run: needs Vision and at least one other configuration "
                                  "evaluated on the same task."))
    sections.append(s3)

    # 4. strips
    s4 = Section("imagination", "4. Real vs imagined tactile")
    for t in study.tasks:
        for mod in MODALITIES:
            folder = study.root / t / f"imag-{mod}"
            if (t, mod) not in study.models:
                if mod in {m for (_, m) in study.models} or IMAGINED_CONFIG[mod] in study.configs:
                    s4.blocks.append(("h3", f"{t}, {MODALITY_LABELS[mod]}"))
                    s4.blocks.append(("text", f"Not run: no imagination model in "
                                              f"{_rel(study, folder)}/."))
                continue
            s4.blocks.append(("h3", f"{TASK_LABELS.get(t, t)} ({t}), {MODALITY_LABELS[mod]}"))
            out = figures_dir / f"strip_{t}_{mod}.png"
            try:
                path, caption = strip_figure(study, t, mod, out)
                written.append(path)
                s4.blocks.append(FigureBlock(path, caption))
            except Exception as exc:  # noqa: BLE001
                study.warnings.append(f"strip {t} {mod}: {exc.__class__.__name__}: {exc}")
                s4.blocks.append(("text", f"Strip not drawn: {exc.__class__.__name__}: {exc}"))
            for name, caption in (
                    ("samples.png", "real (top) vs imagined (bottom) across the contact phases of "
                                    "held-out episodes (tacimag eval-imagination)"),
                    ("denoising.png", "one sample's denoising sequence from noise (k = 100) to "
                                      "the result (k = 0), next to the real signal (the paper's "
                                      "Fig. 3B)"),
                    ("reliability.png", "reliability diagram of the imagined contact "
                                        "probability and the per-frame spread against the "
                                        "error (tacimag eval-imagination --samples K)")):
                if (folder / name).is_file():
                    s4.blocks.append(FigureBlock(folder / name, f"{t}, {MODALITY_LABELS[mod]}: "
                                                            f"{caption}; {_rel(study, folder)}/"
                                                            f"{name}."))
    if not s4.blocks:
        s4.blocks.append(("text", "Not run: no imagination models in this study."))
    sections.append(s4)

    # 5. videos
    s5 = Section("videos", "5. Rollouts")
    picks = pick_videos(study, videos_per_config)
    if picks:
        s5.blocks.append(("videos", picks, videos_per_config))
    else:
        s5.blocks.append(("text", "No rollout videos found (eval.json 'videos')."))
    sections.append(s5)

    # 6. run
    s6 = Section("run", "6. What was run")
    s6.blocks += run_tables(study)
    sections.append(s6)
    return sections, written


def _title(study: Study) -> str:
    return f"TacImag study report: {study.root.resolve().name}"


def _subtitle(study: Study) -> str:
    m = study.meta
    state = "finished " + str(m["finished"]) if m.get("finished") else "not finished"
    return (f"preset {m.get('preset', 'n/a')} · {len(study.tasks)} task(s) · "
            f"{len(study.configs)} configuration(s) · seeds "
            f"{', '.join(map(str, study.seeds)) or 'n/a'} · {state} · report written "
            f"{datetime.now().astimezone().isoformat(timespec='seconds')}")


def _render_markdown(study: Study, sections: list[Section]) -> str:
    lines = [f"# {_title(study)}", "", _subtitle(study), "",
             f"Numbers labelled *{OURS}* are from this study; *{PAPER}* are the TacImag paper's "
             "(another simulator: compare trends, not absolute values).", ""]
    tcount, fcount = 0, 0
    for s in sections:
        lines += [f"## {s.title}", ""]
        for b in s.blocks:
            if isinstance(b, Table):
                tcount += 1
                lines += [table_markdown(b, f"Table {tcount}"), ""]
            elif isinstance(b, FigureBlock):
                fcount += 1
                lines += [f"![Figure {fcount}]({_rel(study, b.path)})", "",
                          f"*Figure {fcount}. {b.caption}*", ""]
            elif b[0] == "h3":
                lines += [f"### {b[1]}", ""]
            elif b[0] == "text":
                lines += [b[1], ""]
            elif b[0] == "videos":
                lines += ["Rollout videos (embedded in report.html):", ""]
                lines += [f"- {t} / {c} / seed {seed}: [{v.name}]({_rel(study, v)})"
                          for t, c, seed, v in b[1]]
                lines.append("")
    if study.warnings:
        lines += ["## Warnings", ""] + [f"- {_md_escape(w)}" for w in study.warnings] + [""]
    return "\n".join(lines)


def _render_html(study: Study, sections: list[Section], *, max_html_bytes: int,
                 max_video_bytes: int) -> str:
    image_cache: dict[Path, str] = {}

    def img(path: Path) -> str | None:
        if path not in image_cache:
            try:
                image_cache[path] = _data_uri("image/png", path.read_bytes())
            except OSError as exc:
                study.warnings.append(f"{path}: {exc}")
                return None
        return image_cache[path]

    # Pass 1: everything but the videos, to know how much room the videos have.
    body, video_slots = [], []
    tcount, fcount = 0, 0
    for s in sections:
        body.append(f'<section id="{s.anchor}"><h2>{_e(s.title)}</h2>')
        for b in s.blocks:
            if isinstance(b, Table):
                tcount += 1
                body.append(table_html(b, f"Table {tcount}"))
            elif isinstance(b, FigureBlock):
                uri = img(b.path)
                if uri is None:
                    continue
                fcount += 1
                body.append(f'<figure><img alt="{_e(b.path.name)}" src="{uri}">'
                            f"<figcaption><b>Figure {fcount}.</b> {_e(b.caption)}</figcaption>"
                            "</figure>")
            elif b[0] == "h3":
                body.append(f"<h3>{_e(b[1])}</h3>")
            elif b[0] == "text":
                body.append(f'<p class="text">{_e(b[1])}</p>')
            elif b[0] == "videos":
                video_slots.append(len(body))
                body.append((b[1], b[2]))
        body.append("</section>")

    def page(parts: list[str]) -> str:
        nav = "".join(f'<a href="#{s.anchor}">{_e(s.title)}</a>' for s in sections)
        warn = ""
        if study.warnings:
            warn = ('<section id="warnings"><h2>Warnings</h2><div class="warn">'
                    + "".join(f"<p>{_e(w)}</p>" for w in study.warnings) + "</div></section>")
        legend = (f'<p class="legend"><span><i class="swatch" style="background:#fefcbf;'
                  f'border:1px solid #d69e2e"></i>best per column (ours)</span><span>'
                  f'<i class="swatch" style="background:#faf5ff;border:1px solid #6b46c1"></i>'
                  f"{_e(PAPER)}: the paper's numbers (another simulator; compare trends)</span>"
                  f'<span><i>not run</i>: missing in this study</span></p>')
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
                f"<title>{_e(_title(study))}</title><style>{_CSS}</style></head><body><main>"
                f"<h1>{_e(_title(study))}</h1><p class=\"subtitle\">{_e(_subtitle(study))}</p>"
                f"<nav>{nav}</nav>{legend}" + "\n".join(parts) + warn
                + "<footer>Written by tacimag.evaluation.report; self-contained: every image "
                "and video is embedded.</footer></main>"
                f"<script>{_SCRIPT}</script></body></html>\n")

    # Pass 2: the videos, within what is left of the size budget.
    budget = max_html_bytes - len(page([p for p in body if isinstance(p, str)])) - 200_000
    autoplay = sum(len(body[slot][0]) for slot in video_slots) <= 12  # else play on demand
    for slot in video_slots:
        picks, per_config = body[slot]
        figs = []
        for t, c, seed, path in picks:
            label = f"{t} / {CONFIG_LABELS.get(c, c)} / seed {seed}: {path.name}"
            try:
                mime, data, note = shrink_video(path, min(max_video_bytes, max(0, budget) * 3 // 4))
            except Exception as exc:  # noqa: BLE001
                study.warnings.append(f"video {path}: {exc.__class__.__name__}: {exc}")
                continue
            size = (len(data) + 2) // 3 * 4
            if size > budget:
                figs.append(f'<figure><p class="text"><i>{_e(label)}: omitted (the report '
                            f"would exceed {max_html_bytes / 1e6:.0f} MB)</i></p></figure>")
                continue
            budget -= size
            uri = _data_uri(mime, data)
            media = (f'<video controls loop muted playsinline preload="auto"'
                     f'{" autoplay" if autoplay else ""} src="{uri}"></video>'
                     if mime.startswith("video/") else f'<img alt="{_e(path.name)}" src="{uri}">')
            cap = _e(label + (f" ({note})" if note else ""))
            figs.append(f"<figure>{media}<figcaption>{cap}</figcaption></figure>")
        body[slot] = ('<p class="text">Closed-loop rollouts of the last evaluated checkpoint '
                      "(cameras, the tactile signal the policy saw: real or imagined), at most "
                      f"{per_config} per task and configuration.</p>"
                      f'<div class="videos">{"".join(figs)}</div>')
    return page(body)


def write_report(study_dir: str | os.PathLike, *, videos_per_config: int = VIDEOS_PER_CONFIG,
                 max_html_mb: float = MAX_HTML_MB, max_video_mb: float = MAX_VIDEO_MB) -> dict:
    """Write ``report.md``, ``report.html`` and ``figures/*.png`` into the study folder.

    Args:
        study_dir: the folder ``tacimag study`` writes (see the module docstring).
        videos_per_config: rollout videos embedded per task and configuration.
        max_html_mb: size budget of report.html; videos that do not fit are left out.
        max_video_mb: a bigger video is re-encoded smaller (or to an animated GIF).

    Returns:
        ``{"md": path, "html": path, "figures": [paths], "warnings": [str]}`` (paths as str).
    """
    study = read_study(study_dir)
    study.root.mkdir(parents=True, exist_ok=True)
    sections, figures = _build_sections(study, videos_per_config=videos_per_config)
    page = _render_html(study, sections, max_html_bytes=int(max_html_mb * 1e6),
                        max_video_bytes=int(max_video_mb * 1e6))
    md = _render_markdown(study, sections)
    md_path, html_path = study.root / "report.md", study.root / "report.html"
    for path, text in ((md_path, md), (html_path, page)):
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    return {"md": str(md_path), "html": str(html_path), "figures": [str(f) for f in figures],
            "warnings": list(study.warnings)}


def format_report_summary(study_dir: str | os.PathLike) -> str:
    """A few lines for a terminal: where the report is, and the headline success table."""
    study = read_study(study_dir)
    html_path = study.root / "report.html"
    lines = []
    if html_path.is_file():
        lines.append(f"report: {html_path} ({html_path.stat().st_size / 1e6:.1f} MB, "
                     f"self-contained) and {study.root / 'report.md'}")
    else:
        lines.append(f"report: not written yet ({html_path})")
    if not study.cells:
        lines.append("no policy evaluations yet")
        return "\n".join(lines)
    lines.append("success rate %, mean over seeds [95% Wilson, pooled rollouts]:")
    head = ["configuration", *study.tasks]
    table = [head]
    for c in study.configs:
        row = [c]
        for t in study.tasks:
            cell = study.cells.get((t, c))
            if cell is None:
                row.append(NOT_RUN)
                continue
            ci = cell.wilson
            text = _pct(cell.mean) + (f" [{_pct(ci[0], 0)}, {_pct(ci[1], 0)}]" if ci else "")
            row.append(text)
        table.append(row)
    widths = [max(len(r[i]) for r in table) for i in range(len(head))]
    for r in table:
        lines.append("  " + "  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())
    return "\n".join(lines)
