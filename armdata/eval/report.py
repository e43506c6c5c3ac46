"""`armdata report RUN_DIR [--output DIR]`: the paper's Tables 3 and 4 and Figure 6 from a tree of eval_info.json
files, each cell from our runs (with its 95 % Wilson interval and episode count) beside the paper's figure.

    armdata report out/eval                          # every eval_info.json under out/eval, any depth -> out/eval/report
    armdata report --suite recipes/eval_paper.yaml --output out/paper [--episodes N]   # run the suite, then report

Rows (methods): `pid`, `fuzzy`, `qlearning` (the paper's PID, fuzzy and classic Q-learning), our Transformer-XL
policy folders (the paper's "DQL (with Transformer-XL)"; labelled `TXL (<the folder's parent>)`, plus any
`--policy.` acting overrides, or the label a suite gives; a fine-tuned folder is `TXL + DQN (...)`, and the
fine-tuning baselines `MLP DQN`, `GTrXL DQN from scratch`, `TXL + self-imitation`, by how `armdata finetune` grew
them, which eval_info.json's `controller.trained` records), and `expert` (the privileged scripted expert, an extra
row the paper has not). Table 3: success on grasp / path_planning / dynamic_obstacles; Table 4: delayed_reach
success per delay (30/60/90 s, read from the run's env `task.delay_s`); Figure 6: decision time per step, p50 and
p99 (ms, log axis; ours are ms, the paper's means hundreds of ms). A cell without a run is shown as missing ("—"),
never filled. Where two runs give the same cell, the one finished last is used and the other is named under Notes.

Writes DIR/report.md, DIR/report.json (every cell's numbers and source file), DIR/table3.png, DIR/table4.png,
DIR/figure6.png, each atomically. DIR must be new, empty, or a previous report output.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from armdata.errors import ConfigError
from armdata.eval.info import EVAL_INFO, wilson_interval

PROG = "armdata report"
TABLE3_TASKS = ("grasp", "path_planning", "dynamic_obstacles")
TASK_TITLES = {"grasp": "Grasp", "path_planning": "PathPlanning", "dynamic_obstacles": "DynamicObstacles",
               "delayed_reach": "DelayedReach"}
DELAYS = (30.0, 60.0, 90.0)
REPORT_FILES = ("report.md", "report.json", "table3.png", "table4.png", "figure6.png")

# The paper's reported figures (../shared/paper/transformer-xl-arm.md: Table 3 "Comparison of operation success
# rates" and Table 4 "Comparison of model memory abilities", section 4.3; Figure 6's means as section 4.2's text
# states them, ms; the figure itself is not in our copy, so the bars its text does not name are missing).
PAPER_ROWS = {"pid": "PID Control", "fuzzy": "Fuzzy Control", "qlearning": "Classic Q-Learning",
              "txl": "DQL (with Transformer-XL)"}
PAPER_TABLE3 = {  # success %, 100 test cases per task
    "pid": {"grasp": 85, "path_planning": 80, "dynamic_obstacles": 75},
    "fuzzy": {"grasp": 78, "path_planning": 75, "dynamic_obstacles": 70},
    "qlearning": {"grasp": 82, "path_planning": 79, "dynamic_obstacles": 76},
    "txl": {"grasp": 95, "path_planning": 90, "dynamic_obstacles": 88},
}
PAPER_TABLE4 = {  # success % after a delay of 30 / 60 / 90 s
    "pid": {30.0: 70, 60.0: 55, 90.0: 40},
    "fuzzy": {30.0: 65, 60.0: 50, 90.0: 35},
    "qlearning": {30.0: 75, 60.0: 60, 90.0: 45},
    "txl": {30.0: 90, 60.0: 75, 90.0: 60},
}
PAPER_FIG6_MS = {  # mean decision time (ms), section 4.2's text
    "pid": {"grasp": 250, "dynamic_obstacles": 290},
    "fuzzy": {"grasp": 320, "path_planning": 350, "dynamic_obstacles": 380},
    "qlearning": {"grasp": 280},
    "txl": {"grasp": 180, "path_planning": 200, "dynamic_obstacles": 220},
}
BASELINE_LABELS = {"pid": "PID", "fuzzy": "fuzzy", "qlearning": "Q-learning", "expert": "expert (privileged)"}
# a fine-tuned folder's row, by its `armdata finetune` (init, method): (label stem, family)
FINETUNED = {("pretrained", "dqn"): ("TXL + DQN", "txl"),
             ("pretrained", "self_imitation"): ("TXL + self-imitation", "self_imitation"),
             ("scratch", "dqn"): ("GTrXL DQN from scratch", "dqn_scratch"),
             ("mlp", "dqn"): ("MLP DQN", "mlp_dqn")}
ORDER = ("pid", "fuzzy", "qlearning", "mlp_dqn", "dqn_scratch", "self_imitation", "txl", "expert")
MISSING = "—"
LABEL_FILE = "suite_cell.json"  # a suite run's label for its cell, beside its eval_info.json


@dataclass
class Cell:
    """One run: a method on a task (and a delay)."""

    method: str  # the row label
    family: str  # pid | fuzzy | qlearning | txl | expert | another baseline's name: the paper's row it maps to
    task: str
    delay: float | None
    successes: int
    episodes: int
    ci95: tuple[float, float]
    dt_p50: float | None
    dt_p99: float | None
    dt_mean: float | None
    dt_steps: int
    source: str
    finished: str = ""
    replaced: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")


def _label(info: dict, path: Path) -> tuple[str, str]:
    """(row label, family) of one eval_info."""
    side = path.parent / LABEL_FILE
    ctrl = info.get("controller") or {}
    kind, name = ctrl.get("kind"), str(ctrl.get("name", "?"))
    family = "txl" if kind == "policy" else name
    if side.is_file():
        s = json.loads(side.read_text())
        return str(s.get("label") or name), str(s.get("family") or family)
    if kind == "policy":
        parent = Path(name).parent.name or Path(name).name
        acting = ctrl.get("acting") or {}
        extra = "; " + ", ".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}"
                                 for k, v in sorted(acting.items())) if acting else ""
        trained = ctrl.get("trained") or {}
        stem, fam = FINETUNED.get((trained.get("init"), trained.get("method")), ("TXL", "txl"))
        return f"{stem} ({parent}{extra})", fam
    return BASELINE_LABELS.get(name, name), family


def _delay(info: dict) -> float | None:
    if info.get("task") != "delayed_reach":
        return None
    d = ((info.get("env") or {}).get("task") or {}).get("delay_s")
    if d is None:
        for o in info.get("env_overrides") or []:
            if o.startswith("--env.task.delay_s="):
                d = o.split("=", 1)[1]
    return float(d) if d is not None else 30.0  # DelayedReachConfig's default


def collect(run_dir: str | Path) -> tuple[dict[tuple, Cell], list[str]]:
    """Every eval_info.json under `run_dir` (any depth) -> {(label, task, delay): Cell}, and notes."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"RUN_DIR={str(run_dir)!r} is invalid: {'it is a file' if run_dir.exists() else 'it does not exist'}; "
                          f"allowed a directory holding {EVAL_INFO} files (armdata eval --output) at any depth")
    paths = sorted(run_dir.rglob(EVAL_INFO))
    if not paths:
        raise ConfigError(f"RUN_DIR={str(run_dir)!r} holds no {EVAL_INFO} (at any depth): run `armdata eval ... "
                          f"--output {run_dir}/NAME` first, or `armdata report --suite recipes/eval_paper.yaml`")
    cells: dict[tuple, Cell] = {}
    notes: list[str] = []
    for p in paths:
        try:
            info = json.loads(p.read_text())
            task = info["task"]
            succ = info["success"]
            k, n = int(succ["successes"]), int(succ["episodes"])
        except (ValueError, KeyError, TypeError) as e:
            notes.append(f"skipped {p}: not an eval_info.json this report reads ({type(e).__name__}: {e})")
            continue
        label, family = _label(info, p)
        dt = info.get("decision_time") or {}
        lo, hi = wilson_interval(k, n)
        cell = Cell(label, family, task, _delay(info), k, n, (lo, hi), dt.get("p50"), dt.get("p99"), dt.get("mean"),
                    int(dt.get("steps") or 0), str(p), str((info.get("run") or {}).get("finished", "")))
        key = (label, task, cell.delay)
        if key in cells:
            old = cells[key]
            keep, drop = (cell, old) if cell.finished >= old.finished else (old, cell)
            keep.replaced = old.replaced + cell.replaced + [drop.source]
            cells[key] = keep
            notes.append(f"{label} on {task}{f' ({drop.delay:g} s)' if drop.delay else ''}: two runs, using "
                         f"{keep.source} (finished last), not {drop.source}")
        else:
            cells[key] = cell
    if not cells:
        raise ConfigError(f"RUN_DIR={str(run_dir)!r}: none of its {len(paths)} {EVAL_INFO} files could be read")
    return cells, notes


def _rows(cells: dict[tuple, Cell]) -> list[tuple[str, str]]:
    """(label, family) of every method, in the paper's order, then the expert, then the rest."""
    seen = {(c.method, c.family) for c in cells.values()}
    for fam in ("pid", "fuzzy", "qlearning"):  # the paper's rows are always shown, missing or not
        if not any(f == fam for _, f in seen):
            seen.add((BASELINE_LABELS[fam], fam))
    if not any(f == "txl" for _, f in seen):
        seen.add(("TXL", "txl"))
    rank = {f: i for i, f in enumerate(ORDER)}
    return sorted(seen, key=lambda x: (rank.get(x[1], len(ORDER)), x[0]))


def _pct(c: Cell | None) -> str:
    if c is None:
        return MISSING
    lo, hi = c.ci95
    return f"{100 * c.rate:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] ({c.successes}/{c.episodes})"


def _paper(v) -> str:
    return MISSING if v is None else f"{v:g}"


def _ms(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return MISSING
    return f"{x:.3g}" if x < 100 else f"{x:.0f}"


def markdown(cells: dict[tuple, Cell], notes: list[str], run_dir: str) -> str:
    rows = _rows(cells)
    L = [f"# Paper comparison: Tables 3 and 4, Figure 6 (`armdata report {run_dir}`)", "",
         "Every cell of ours is a closed-loop run (`armdata eval`, held-out seeds from 1,000,000): success % with "
         "its 95 % Wilson interval and (successes/episodes); **paper** is the figure the paper reports "
         "(../shared/paper/transformer-xl-arm.md, Tables 3-4, section 4.2). "
         f"{MISSING} = no run (or no figure in the paper), never filled in.", "",
         "## Table 3: success rate per task", "",
         "| method | paper's row | " + " | ".join(f"{TASK_TITLES[t]} (ours) | paper %" for t in TABLE3_TASKS) + " |",
         "|---|---|" + "---:|---:|" * len(TABLE3_TASKS)]
    for label, fam in rows:
        cols = [_pct(cells.get((label, t, None))) + " | " + _paper(PAPER_TABLE3.get(fam, {}).get(t))
                for t in TABLE3_TASKS]
        L.append(f"| {label} | {PAPER_ROWS.get(fam, MISSING)} | " + " | ".join(cols) + " |")
    L += ["", "![Table 3](table3.png)", "", "## Table 4: DelayedReach success per delay (memory)", "",
          "| method | paper's row | " + " | ".join(f"{d:g} s (ours) | paper %" for d in DELAYS) + " |",
          "|---|---|" + "---:|---:|" * len(DELAYS)]
    delays = sorted({c.delay for c in cells.values() if c.task == "delayed_reach" and c.delay not in DELAYS})
    for label, fam in rows:
        cols = [_pct(cells.get((label, "delayed_reach", d))) + " | " + _paper(PAPER_TABLE4.get(fam, {}).get(d))
                for d in DELAYS]
        L.append(f"| {label} | {PAPER_ROWS.get(fam, MISSING)} | " + " | ".join(cols) + " |")
    if delays:
        L += ["", "Other delays run: " + ", ".join(
            f"{c.method} at {c.delay:g} s: {_pct(c)}" for c in cells.values()
            if c.task == "delayed_reach" and c.delay in delays) + "."]
    L += ["", "![Table 4](table4.png)", "", "## Figure 6: decision time per step (ms)", "",
          "Ours: per step, from the raw observation handed to the controller to its command (docs/evaluation.md), "
          "p50 / p99 (mean) over every step, on this machine's CPU (compare `--workers 1` runs of one sitting: "
          "docs/evaluation.md#decision-time-paper-42). Paper: the mean decision time section 4.2 states.", "",
          "| method | " + " | ".join(f"{TASK_TITLES[t]} p50 / p99 (mean) | paper ms" for t in TABLE3_TASKS) + " |",
          "|---|" + "---:|---:|" * len(TABLE3_TASKS)]
    for label, fam in rows:
        cols = []
        for t in TABLE3_TASKS:
            c = cells.get((label, t, None))
            ours = MISSING if c is None or c.dt_p50 is None else \
                f"{_ms(c.dt_p50)} / {_ms(c.dt_p99)} ({_ms(c.dt_mean)}; {c.dt_steps} steps)"
            cols.append(ours + " | " + _paper(PAPER_FIG6_MS.get(fam, {}).get(t)))
        L.append(f"| {label} | " + " | ".join(cols) + " |")
    L += ["", "![Figure 6](figure6.png)", "", "## Sources", ""]
    for key in sorted(cells, key=lambda k: (k[1], k[2] or 0, k[0])):
        c = cells[key]
        L.append(f"- {c.method}, {c.task}{f' {c.delay:g} s' if c.delay is not None else ''}: `{c.source}`")
    if notes:
        L += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(L) + "\n"


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _colors(rows):
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {label: cmap(i % 10) for i, (label, _) in enumerate(rows)}


def _grouped(rows) -> tuple[float, list[tuple[str, str, str, float]]]:
    """The bar width, and (label, family, task, x) of every method's bar at every Table 3 task: grouped by task."""
    w = 0.8 / max(1, len(rows))
    return w, [(label, fam, t, j + (i - (len(rows) - 1) / 2) * w)
               for i, (label, fam) in enumerate(rows) for j, t in enumerate(TABLE3_TASKS)]


def plot_table3(cells, rows, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.8))
    colors = _colors(rows)
    w, bars = _grouped(rows)
    for label, fam, t, x in bars:
        c = cells.get((label, t, None))
        if c is not None:
            lo, hi = c.ci95
            ax.bar(x, 100 * c.rate, w * 0.9, color=colors[label], yerr=[[max(0.0, 100 * (c.rate - lo))],
                                                                       [max(0.0, 100 * (hi - c.rate))]],
                   capsize=2, ecolor="0.3")
            ax.text(x, 1, f"n={c.episodes}", ha="center", va="bottom", fontsize=6, rotation=90, color="w")
        else:
            ax.text(x, 2, MISSING, ha="center", va="bottom", fontsize=9, color=colors[label])
        p = PAPER_TABLE3.get(fam, {}).get(t)
        if p is not None:
            ax.plot([x - w * 0.45, x + w * 0.45], [p, p], color="k", lw=1.5, ls="--")
    _legend(ax, rows, colors, paper="paper's figure (dashed)")
    ax.set_xticks(range(len(TABLE3_TASKS)), [TASK_TITLES[t] for t in TABLE3_TASKS])
    ax.set_ylabel("success % (95 % Wilson interval)")
    ax.set_ylim(0, 105)
    ax.set_title("Table 3: operation success rate, ours (bars) vs the paper (dashed)")
    _save(fig, path)


def plot_table4(cells, rows, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8))
    colors = _colors(rows)
    drawn: set[str] = set()
    for label, fam in rows:
        got = [cells.get((label, "delayed_reach", d)) for d in DELAYS]
        if any(c is not None for c in got):  # a missing delay breaks the line (NaN), it is not bridged
            r = [100 * c.rate if c is not None else float("nan") for c in got]
            err = [[max(0.0, 100 * (c.rate - c.ci95[0])) if c is not None else 0.0 for c in got],
                   [max(0.0, 100 * (c.ci95[1] - c.rate)) if c is not None else 0.0 for c in got]]
            ax.errorbar(DELAYS, r, yerr=err, marker="o", capsize=3, color=colors[label], label=f"{label} (ours)")
        paper = PAPER_TABLE4.get(fam)
        if paper and fam not in drawn:  # the paper's row once per family (its first of our rows' colour)
            drawn.add(fam)
            ax.plot(list(paper), list(paper.values()), ls="--", marker="x", color=colors[label], alpha=0.7,
                    label=f"{PAPER_ROWS[fam]} (paper)")
    ax.set_xticks(DELAYS, [f"{d:g} s" for d in DELAYS])
    ax.set_xlim(20, 100)
    ax.set_ylim(0, 105)
    ax.set_xlabel("delay between the cue and the go signal")
    ax.set_ylabel("DelayedReach success % (95 % Wilson interval)")
    ax.set_title("Table 4: memory, ours (solid) vs the paper (dashed)")
    ax.legend(fontsize=7, loc="lower left", ncol=2)
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_figure6(cells, rows, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.8))
    colors = _colors(rows)
    w, bars = _grouped(rows)
    for label, fam, t, x in bars:
        c = cells.get((label, t, None))
        if c is not None and c.dt_p50:
            ax.bar(x, c.dt_p50, w * 0.9, color=colors[label])
            if c.dt_p99:
                ax.plot([x, x], [c.dt_p50, c.dt_p99], color="0.2", lw=1)
                ax.plot(x, c.dt_p99, marker="_", color="0.2", ms=8)
        p = PAPER_FIG6_MS.get(fam, {}).get(t)
        if p is not None:
            ax.plot(x, p, marker="*", color=colors[label], ms=11, mec="k", mew=0.6)
    _legend(ax, rows, colors, paper="paper's mean (star)")
    ax.set_yscale("log")
    ax.set_xticks(range(len(TABLE3_TASKS)), [TASK_TITLES[t] for t in TABLE3_TASKS])
    ax.set_ylabel("decision time per step, ms (log)")
    ax.set_title("Figure 6: decision time, ours p50 (bar) to p99 (tick) vs the paper's mean (star)")
    ax.grid(axis="y", which="both", alpha=0.3)
    _save(fig, path)


def _legend(ax, rows, colors, paper: str) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color=colors[label], label=label) for label, _ in rows]
    handles.append(Line2D([], [], color="k", ls="--" if "dashed" in paper else "none",
                          marker="*" if "star" in paper else None, label=paper))
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    _atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def check_output(out: Path, allowed: tuple[str, ...] = REPORT_FILES) -> None:
    """ConfigError unless `out` is new, empty, or holds only a previous report's files (and `allowed` ones)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--output={str(out)!r} is invalid: it is a file; allowed a new or empty directory, or a "
                          "previous report output")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in allowed and not p.name.startswith("."))
        if other:
            shown = ", ".join(other[:5]) + (f", ... ({len(other)} entries)" if len(other) > 5 else "")
            raise ConfigError(f"--output={str(out)!r} is invalid: it holds something else ({shown}); allowed a new "
                              f"or empty directory, or a previous report output ({', '.join(allowed)})")


def write_report(run_dir: str | Path, out: str | Path) -> Path:
    """Tables 3-4 and Figure 6 of the eval_info.json files under `run_dir`, written into `out`; -> report.md."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    cells, notes = collect(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = _rows(cells)
    md = markdown(cells, notes, str(run_dir))
    data = {"run_dir": str(run_dir), "cells": [
        {"method": c.method, "family": c.family, "task": c.task, "delay_s": c.delay, "successes": c.successes,
         "episodes": c.episodes, "rate": c.rate, "ci95": list(c.ci95), "decision_ms": {
             "p50": c.dt_p50, "p99": c.dt_p99, "mean": c.dt_mean, "steps": c.dt_steps},
         "paper": {"success_pct": (PAPER_TABLE4.get(c.family, {}).get(c.delay) if c.task == "delayed_reach"
                                   else PAPER_TABLE3.get(c.family, {}).get(c.task)),
                   "decision_ms": PAPER_FIG6_MS.get(c.family, {}).get(c.task)},
         "source": c.source} for c in cells.values()], "notes": notes,
        "paper": {"table3": PAPER_TABLE3, "table4": {k: {f"{d:g}": v for d, v in t.items()}
                                                     for k, t in PAPER_TABLE4.items()}, "figure6_ms": PAPER_FIG6_MS}}
    plot_table3(cells, rows, out / "table3.png")
    plot_table4(cells, rows, out / "table4.png")
    plot_figure6(cells, rows, out / "figure6.png")
    _atomic(out / "report.json", lambda tmp: tmp.write_text(json.dumps(data, indent=2) + "\n"))
    _atomic(out / "report.md", lambda tmp: tmp.write_text(md))
    return out / "report.md"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        usage=f"{PROG} RUN_DIR [--output DIR]\n       {PROG} --suite RECIPE.yaml --output DIR [--episodes N] "
              "[--workers N] [--dry-run]",
        description="The paper's Table 3 (success per task), Table 4 (DelayedReach success per delay) and Figure 6\n"
                    "(decision time) from every eval_info.json under RUN_DIR, each cell of ours with its 95 % Wilson\n"
                    "interval and episode count beside the paper's figure; missing cells shown as missing.\n"
                    "Writes report.md, report.json, table3.png, table4.png, figure6.png.",
        epilog="--suite runs every method x cell of a suite recipe (recipes/eval_paper.yaml) through `armdata eval`\n"
               "into DIR/runs/<method>/<cell>/ (cells already done with the same episodes are skipped, so a\n"
               "stopped suite resumes), then writes the report into DIR.")
    p.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="a directory tree holding eval_info.json files")
    p.add_argument("--output", metavar="DIR", default=None,
                   help="where the report goes (default RUN_DIR/report; with --suite: required, the runs go to "
                        "DIR/runs)")
    p.add_argument("--suite", metavar="RECIPE.yaml", default=None, help="run this suite recipe first")
    p.add_argument("--episodes", type=int, default=None, help="with --suite: episodes of every cell (default: the "
                                                               "recipe's)")
    p.add_argument("--workers", type=int, default=None, help="with --suite: workers of every run (default: the "
                                                              "recipe's)")
    p.add_argument("--dry-run", action="store_true", help="with --suite: list the runs, run nothing")
    return p


def main(argv: list[str], controller_loader=None) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        if args.suite:
            from armdata.eval.suite import run_suite

            if args.run_dir:
                raise ConfigError(f"RUN_DIR={args.run_dir!r} is invalid with --suite: the suite's runs go to "
                                  "--output DIR/runs")
            if not args.output:
                raise ConfigError("--suite needs --output DIR (the runs go to DIR/runs, the report to DIR)")
            return run_suite(args.suite, Path(args.output), episodes=args.episodes, workers=args.workers,
                             controller_loader=controller_loader, dry_run=args.dry_run)
        if args.episodes is not None or args.workers is not None or args.dry_run:
            raise ConfigError("--episodes, --workers and --dry-run go with --suite only")
        if not args.run_dir:
            raise ConfigError("give RUN_DIR (a directory of eval_info.json files) or --suite RECIPE.yaml")
        out = Path(args.output) if args.output else Path(args.run_dir) / "report"
        check_output(out)
        path = write_report(args.run_dir, out)
    except ConfigError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    print(path.read_text())
    print(f"wrote {path} (and report.json, table3.png, table4.png, figure6.png in {path.parent})")
    return 0
