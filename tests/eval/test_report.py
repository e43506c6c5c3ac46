"""`armdata report`: Tables 3-4 and Figure 6 from a tree of eval_info.json files, every cell with its Wilson
interval and episode count beside the paper's figure, missing cells shown as missing; bad inputs refused; the
suite runner end to end at a tiny size (and resuming)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from armdata.cli import main
from armdata.eval import wilson_interval
from armdata.eval.report import MISSING, PAPER_TABLE3, collect

REPO = Path(__file__).resolve().parents[2]
PNG = b"\x89PNG\r\n\x1a\n"


def _write(path: Path, *, task: str, kind: str, name: str, k: int, n: int, delay: float | None = None,
           acting: dict | None = None, p50: float = 1.0, finished: str = "2025-01-01T00:00:00") -> Path:
    env_task = {"type": task} | ({"delay_s": delay} if delay is not None else {})
    info = {"per_episode": [], "aggregated": {"pc_success": 100.0 * k / n}, "format": 1, "task": task,
            "controller": {"kind": kind, "name": name, **({"acting": acting or {}} if kind == "policy" else {})},
            "success": {"successes": k, "episodes": n, "rate": k / n, "ci95": list(wilson_interval(k, n))},
            "decision_time": {"unit": "ms", "mean": p50 * 1.2, "p50": p50, "p99": p50 * 3, "steps": 10 * n,
                              "workers": 1},
            "env_overrides": [f"--env.task.delay_s={delay:g}"] if delay is not None else [],
            "env": {"task": env_task}, "run": {"finished": finished}, "seed_start": 1_000_000}
    path.mkdir(parents=True, exist_ok=True)
    (path / "eval_info.json").write_text(json.dumps(info))
    return path / "eval_info.json"


@pytest.fixture
def runs(tmp_path) -> Path:
    r = tmp_path / "runs"
    _write(r / "pid" / "grasp", task="grasp", kind="baseline", name="pid", k=80, n=100, p50=0.05)
    _write(r / "deep" / "er" / "q" / "pp", task="path_planning", kind="baseline", name="qlearning", k=3, n=50)
    _write(r / "txl" / "g", task="grasp", kind="policy", name="pretrained/grasp", k=99, n=100, p50=1.6)
    _write(r / "x" / "expert_do", task="dynamic_obstacles", kind="baseline", name="expert", k=10, n=10)
    _write(r / "pid" / "dr30", task="delayed_reach", kind="baseline", name="pid", k=7, n=10, delay=30)
    _write(r / "pid" / "dr90", task="delayed_reach", kind="baseline", name="pid", k=0, n=10, delay=90)
    return r


def _row(md: str, table: str, label: str) -> list[str]:
    section = md.split(table, 1)[1].split("\n## ", 1)[0]
    line = next(ln for ln in section.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_every_cell_with_its_interval_and_the_papers_figure(runs, tmp_path):
    out = tmp_path / "report"
    assert main(["report", str(runs), "--output", str(out)]) == 0
    md = (out / "report.md").read_text()
    lo, hi = wilson_interval(80, 100)
    pid = _row(md, "## Table 3", "PID")
    # method, paper's row, then (ours, paper) per task: grasp, path_planning, dynamic_obstacles
    assert pid[1] == "PID Control"
    assert pid[2] == f"80.0 % [{100 * lo:.1f}, {100 * hi:.1f}] (80/100)" and pid[3] == "85"
    assert pid[4] == MISSING and pid[5] == "80" and pid[6] == MISSING and pid[7] == "75"
    q = _row(md, "## Table 3", "Q-learning")
    assert q[4].endswith("(3/50)") and q[2] == MISSING and q[3] == str(PAPER_TABLE3["qlearning"]["grasp"])
    fuzzy = _row(md, "## Table 3", "fuzzy")  # a paper row without any run of ours: shown, all missing
    assert fuzzy[2] == fuzzy[4] == fuzzy[6] == MISSING and fuzzy[3] == "78"
    txl = _row(md, "## Table 3", "TXL (pretrained)")
    assert txl[1] == "DQL (with Transformer-XL)" and txl[2].endswith("(99/100)") and txl[3] == "95"
    expert = _row(md, "## Table 3", "expert (privileged)")
    assert expert[1] == MISSING and expert[6].startswith("100.0 % [") and expert[7] == MISSING
    t4 = _row(md, "## Table 4", "PID")
    lo, hi = wilson_interval(7, 10)
    assert t4[2] == f"70.0 % [{100 * lo:.1f}, {100 * hi:.1f}] (7/10)" and t4[3] == "70"
    assert t4[4] == MISSING and t4[5] == "55"  # 60 s not run
    assert t4[6].startswith("0.0 % [0.0, ") and t4[6].endswith("(0/10)") and t4[7] == "40"
    f6 = _row(md, "## Figure 6", "PID")
    assert f6[1].startswith("0.05 / 0.15 (0.06") and f6[2] == "250" and f6[3] == MISSING
    for png in ("table3.png", "table4.png", "figure6.png"):
        assert (out / png).read_bytes()[:8] == PNG
    data = json.loads((out / "report.json").read_text())
    assert len(data["cells"]) == 6
    assert not list(out.glob(".*tmp"))
    # a second report into the same directory replaces the first
    assert main(["report", str(runs), "--output", str(out)]) == 0


def test_policy_acting_overrides_make_their_own_row_and_a_duplicate_cell_keeps_the_last(runs, tmp_path):
    _write(runs / "alone", task="path_planning", kind="policy", name="pretrained/path_planning", k=9, n=10,
           acting={"shield": False})
    _write(runs / "again" / "pid", task="grasp", kind="baseline", name="pid", k=50, n=100,
           finished="2025-06-01T00:00:00")
    cells, notes = collect(runs)
    assert cells[("TXL (pretrained; shield=false)", "path_planning", None)].successes == 9
    assert cells[("PID", "grasp", None)].successes == 50 and any("two runs" in n for n in notes)


@pytest.mark.parametrize("init, method, label, family", [
    ("pretrained", "dqn", "TXL + DQN (tuned)", "txl"), ("mlp", "dqn", "MLP DQN (tuned)", "mlp_dqn"),
    ("scratch", "dqn", "GTrXL DQN from scratch (tuned)", "dqn_scratch"),
    ("pretrained", "self_imitation", "TXL + self-imitation (tuned)", "self_imitation")])
def test_fine_tuned_folders_and_their_baselines_get_rows_of_their_own(tmp_path, init, method, label, family):
    info = _write(tmp_path / "runs" / "ft", task="grasp", kind="policy", name="out/tuned/grasp", k=9, n=10)
    d = json.loads(info.read_text())
    d["controller"]["trained"] = {"type": "txl_dqn", "init": init, "method": method, "env_steps": 2000}
    info.write_text(json.dumps(d))
    _write(tmp_path / "runs" / "txl", task="grasp", kind="policy", name="out/policies/grasp", k=5, n=10)
    cells, _ = collect(tmp_path / "runs")
    assert cells[(label, "grasp", None)].family == family and cells[(label, "grasp", None)].successes == 9
    assert cells[("TXL (policies)", "grasp", None)].successes == 5  # a pretrained folder's row, as before


def test_bad_inputs_are_refused(tmp_path, runs, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "holds no eval_info.json" in capsys.readouterr().err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main(["report", str(runs), "--output", str(busy)]) == 2
    assert "holds something else (notes.txt)" in capsys.readouterr().err
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt"]
    assert main(["report", str(runs), "--episodes", "3"]) == 2
    assert main(["report", "--suite", str(tmp_path / "none.yaml"), "--output", str(tmp_path / "o")]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("cells: [{task: grasp}]\nmethods: [{target: expert, colour: red}]\n")
    assert main(["report", "--suite", str(bad), "--output", str(tmp_path / "o")]) == 2
    assert "colour" in capsys.readouterr().err


def test_the_suite_runs_every_cell_then_reports_and_resumes(tmp_path, capsys):
    recipe = tmp_path / "suite.yaml"
    recipe.write_text(f"""episodes: 5
workers: 1
cells:
  - {{task: grasp}}
  - {{task: delayed_reach, delay_s: 2}}
methods:
  - {{target: expert}}
  - {{target: {REPO / 'pretrained' / 'grasp'}, tasks: [grasp], name: txl_grasp, label: "TXL (pretrained, alone)"}}
""")
    out = tmp_path / "paper"
    assert main(["report", "--suite", str(recipe), "--output", str(out), "--episodes", "2"]) == 0
    for d in ("expert/grasp", "expert/delayed_reach_2s", "txl_grasp/grasp"):
        assert (out / "runs" / d / "eval_info.json").is_file(), d
    md = (out / "report.md").read_text()
    txl = _row(md, "## Table 3", "TXL (pretrained, alone)")
    assert txl[2].endswith("/2)") and txl[4] == MISSING
    assert _row(md, "## Table 3", "expert (privileged)")[2].endswith("/2)")
    assert "expert (privileged) at 2 s:" in md  # a delay outside the paper's 30/60/90 is listed apart
    assert (out / "figure6.png").read_bytes()[:8] == PNG
    capsys.readouterr()
    before = (out / "runs" / "expert" / "grasp" / "eval_info.json").stat().st_mtime_ns
    assert main(["report", "--suite", str(recipe), "--output", str(out), "--episodes", "2"]) == 0
    assert "3 already done" in capsys.readouterr().err
    assert (out / "runs" / "expert" / "grasp" / "eval_info.json").stat().st_mtime_ns == before
