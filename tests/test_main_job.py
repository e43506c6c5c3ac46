"""The README's main job (`./run.sh` -> scripts/main_job.sh), end to end at a tiny size: build the four datasets,
pretrain, fine-tune as a DQN (and the memoryless MLP DQN baseline), evaluate the policies and the baselines, and
report. The contract: it exits 0, prints the report, and the report holds every cell the pipeline ran, each with
its episodes and interval, the paper's tables' missing cells (DelayedReach shielded) shown missing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TABLE3 = ["grasp", "path_planning", "dynamic_obstacles"]
DELAYS = [30.0, 60.0, 90.0]
ALL_CELLS = [(t, None) for t in TABLE3] + [("delayed_reach", d) for d in DELAYS]
TINY = {"EPISODES": "2", "EPOCHS": "1", "FT_STEPS": "96", "EVAL_EPISODES": "1", "EXPERT_EPISODES": "1",
        "FT_ARGS": "--workers=1 --lanes=2 --round_steps=16 --learning_starts=32 --batch_size=32 "
                   "--value_warmup=2 --updates_per_step=0.5"}


def test_the_main_job_runs_the_whole_pipeline_and_reports_every_cell(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, **TINY, "OUT": str(out), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(["bash", str(REPO / "scripts" / "main_job.sh")], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "## Table 3" in proc.stdout and f"report {out / 'eval' / 'report.md'}" in proc.stdout

    for path in ("datasets/grasp/meta/info.json", "policies/grasp/model.safetensors",
                 "tuned/grasp/model.safetensors", "tuned/mlp_dqn_grasp/model.safetensors", "grasp_episodes.rrd",
                 "eval/report.md", "eval/table3.png", "eval/table4.png", "eval/figure6.png"):
        assert (out / path).is_file(), path
    report = json.loads((out / "eval" / "report.json").read_text())
    cells = {(c["method"], c["task"], c["delay_s"]): c for c in report["cells"]}
    expected = [(m, t, d) for m in ("PID", "fuzzy", "Q-learning", "expert (privileged)") for t, d in ALL_CELLS]
    expected += [(m, t, d) for m in ("TXL (pretrained, alone)", "MLP DQN (10,000 env steps)",
                                     "TXL + DQN (fine-tuned, alone)") for t, d in ALL_CELLS]
    expected += [("TXL (pretrained, shielded)", t, None) for t in ("path_planning", "dynamic_obstacles")]
    expected += [("TXL + DQN (fine-tuned, shielded)", "dynamic_obstacles", None)]
    expected += [("TXL (policies)", "grasp", None), ("TXL (policies)", "path_planning", None),
                 ("TXL + DQN (tuned)", "grasp", None), ("MLP DQN (tuned)", "grasp", None)]
    missing = [k for k in expected if k not in cells]
    assert not missing, f"cells missing from the report: {missing} (has {sorted(cells)})"
    for key in expected:
        c = cells[key]
        assert c["episodes"] == 1 and 0 <= c["successes"] <= 1, key
        assert 0 <= c["ci95"][0] <= c["rate"] <= c["ci95"][1] <= 1 + 1e-9, key
        assert c["decision_ms"]["steps"] > 0 and c["decision_ms"]["p50"] > 0, key
    assert cells[("MLP DQN (tuned)", "grasp", None)]["family"] == "mlp_dqn"
    assert cells[("TXL + DQN (tuned)", "grasp", None)]["family"] == "txl"
    # no DelayedReach folder acts through a shield: those cells are shown missing, never filled
    assert not any(m.endswith("shielded)") and t == "delayed_reach" for m, t, _ in cells)
    md = (out / "eval" / "report.md").read_text()
    table4 = md[md.index("## Table 4"):]
    row = next(line for line in table4.splitlines() if line.startswith("| TXL + DQN (fine-tuned, shielded) |"))
    assert row.count("—") >= 3
