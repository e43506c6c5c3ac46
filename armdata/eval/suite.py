"""A suite of closed-loop runs (method x cell) from a recipe, run through `armdata eval`, then reported.

    armdata report --suite recipes/eval_paper.yaml --output out/paper [--episodes N] [--workers N] [--dry-run]

The recipe (recipes/eval_paper.yaml):

    episodes: 100            # per cell, unless a cell says otherwise
    workers: 1
    seed: 1000000
    cells:                   # the paper's table cells
      - {task: grasp}
      - {task: delayed_reach, delay_s: 30, episodes: 50}
    methods:                 # every method runs every cell of its `tasks` (default: all cells)
      - {target: pid}
      - {target: pretrained/path_planning, tasks: [path_planning], args: [--policy.shield=false],
         label: "TXL (pretrained, alone)", name: txl_pretrained}

Each run goes to DIR/runs/<method name>/<task>[_<delay>s]/eval_info.json, with the method's label beside it
(`suite_cell.json`, read by the report). A run whose eval_info.json is there with the same episodes, seed and
arguments is skipped, so a stopped suite resumes where it stopped. A run that fails (a baseline not registered, a
Q-table not trained, a policy folder missing) is reported and skipped; its cell shows as missing in the report,
and the command exits 1.
"""

from __future__ import annotations

import json
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from armdata.constants import TASKS
from armdata.errors import ConfigError
from armdata.eval.info import EVAL_INFO
from armdata.eval.report import BASELINE_LABELS

PROG = "armdata report --suite"
REPO = Path(__file__).resolve().parents[2]
_CELL_KEYS = {"task", "delay_s", "episodes"}
_METHOD_KEYS = {"target", "tasks", "args", "label", "name", "family"}
_TOP_KEYS = {"episodes", "workers", "seed", "cells", "methods"}


@dataclass
class Run:
    method: str  # the directory name of the method
    target: str  # what `armdata eval` gets: a baseline name or a policy folder
    label: str
    family: str
    task: str
    delay_s: float | None
    episodes: int
    seed: int
    workers: int
    args: list[str]

    @property
    def cell(self) -> str:
        return self.task + (f"_{self.delay_s:g}s" if self.delay_s is not None else "")

    def argv(self, out: Path) -> list[str]:
        extra = [f"--env.task.delay_s={self.delay_s:g}"] if self.delay_s is not None else []
        return [self.target, "--task", self.task, "--episodes", str(self.episodes), "--seed", str(self.seed),
                "--workers", str(self.workers), "--output", str(out), *extra, *self.args]


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_") or "method"


def load_suite(path: str | Path, episodes: int | None = None, workers: int | None = None) -> list[Run]:
    """The runs of a suite recipe (ConfigError naming a bad key or value)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--suite={str(path)!r} is invalid: no such file (e.g. recipes/eval_paper.yaml)")
    doc = yaml.safe_load(path.read_text()) or {}
    bad = set(doc) - _TOP_KEYS
    if bad:
        raise ConfigError(f"{path}: unknown keys {sorted(bad)}; allowed {sorted(_TOP_KEYS)}")
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes={episodes} is invalid: allowed an integer >= 1")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers={workers} is invalid: allowed an integer >= 1")
    cells, methods = doc.get("cells") or [], doc.get("methods") or []
    if not cells or not methods:
        raise ConfigError(f"{path}: needs a non-empty `cells` list and a non-empty `methods` list")
    runs: list[Run] = []
    names: dict[str, str] = {}
    for m in methods:
        if not isinstance(m, dict) or "target" not in m or set(m) - _METHOD_KEYS:
            raise ConfigError(f"{path}: method {m!r} is invalid: a mapping with `target` and optionally "
                              f"{sorted(_METHOD_KEYS - {'target'})}")
        target = str(m["target"])
        if "/" in target and not Path(target).exists() and (REPO / target).exists():
            target = str(REPO / target)  # a folder named relative to the repository
        is_folder = "/" in target or Path(target).is_dir()
        name = _slug(str(m.get("name") or m["target"]))
        if names.get(name, target) != target:
            raise ConfigError(f"{path}: two methods share the directory name {name!r}: give one a `name`")
        names[name] = target
        default = (f"TXL ({Path(target).parent.name or Path(target).name})" if is_folder
                   else BASELINE_LABELS.get(target, target))
        label = str(m.get("label") or default)
        family = str(m.get("family") or ("txl" if is_folder else target))
        tasks = m.get("tasks")
        for c in cells:
            if not isinstance(c, dict) or "task" not in c or set(c) - _CELL_KEYS:
                raise ConfigError(f"{path}: cell {c!r} is invalid: a mapping with `task` and optionally "
                                  "`delay_s`, `episodes`")
            if c["task"] not in TASKS:
                raise ConfigError(f"{path}: cell task {c['task']!r} is invalid: choose one of {', '.join(TASKS)}")
            if tasks is not None and c["task"] not in tasks:
                continue
            delay = c.get("delay_s")
            if delay is not None and c["task"] != "delayed_reach":
                raise ConfigError(f"{path}: cell {c!r}: delay_s applies to delayed_reach only")
            runs.append(Run(name, target, label, family, c["task"], None if delay is None else float(delay),
                            int(episodes or c.get("episodes") or doc.get("episodes") or 100),
                            int(doc.get("seed", 1_000_000)), int(workers or doc.get("workers") or 1),
                            [str(a) for a in m.get("args") or []]))
    return runs


def _done(run: Run, out: Path) -> bool:
    f = out / EVAL_INFO
    if not f.is_file():
        return False
    try:
        info = json.loads(f.read_text())
    except ValueError:
        return False
    cmd = (info.get("run") or {}).get("command") or []
    return (info.get("success", {}).get("episodes") == run.episodes and info.get("seed_start") == run.seed
            and all(a in cmd for a in run.args) and info.get("task") == run.task)


def run_suite(recipe: str | Path, out: Path, *, episodes: int | None = None, workers: int | None = None,
              controller_loader=None, dry_run: bool = False) -> int:
    """Run every not-yet-done run of `recipe` into out/runs, then write the report into out."""
    from armdata.eval import command
    from armdata.eval.report import REPORT_FILES, check_output, write_report

    runs = load_suite(recipe, episodes, workers)
    check_output(out, allowed=(*REPORT_FILES, "runs"))
    todo = [r for r in runs if not _done(r, out / "runs" / r.method / r.cell)]
    print(f"{PROG}: {len(runs)} runs in {recipe}, {len(runs) - len(todo)} already done in {out / 'runs'}",
          file=sys.stderr)
    if dry_run:
        for r in runs:
            state = "to run" if r in todo else "done"
            print(f"  [{state}] armdata eval {' '.join(r.argv(out / 'runs' / r.method / r.cell))}")
        return 0
    failed = []
    for i, r in enumerate(todo):
        d = out / "runs" / r.method / r.cell
        argv = r.argv(d)
        print(f"{PROG}: [{i + 1}/{len(todo)}] armdata eval {' '.join(argv)}", file=sys.stderr, flush=True)
        t0 = time.time()
        rc = command.main(argv, controller_loader=controller_loader)
        if rc != 0:
            failed.append(f"{r.method} on {r.cell} (exit {rc})")
            continue
        (d / "suite_cell.json").write_text(json.dumps({"label": r.label, "family": r.family, "suite": str(recipe),
                                                       "seconds": time.time() - t0}) + "\n")
    if not any((out / "runs").rglob(EVAL_INFO)) if (out / "runs").is_dir() else True:
        print(f"{PROG}: error: no run succeeded, so there is nothing to report ({'; '.join(failed)})",
              file=sys.stderr)
        return 1
    path = write_report(out / "runs", out)
    print(path.read_text())
    print(f"wrote {path} (and report.json, table3.png, table4.png, figure6.png in {path.parent})")
    if failed:
        print(f"{PROG}: {len(failed)} runs failed (their cells are missing in the report): {'; '.join(failed)}",
              file=sys.stderr)
        return 1
    return 0
