# The paper's comparison (Tables 3 and 4, Figure 6): every method on every cell, through `armdata eval`.
#   armdata report --suite recipes/eval_paper.yaml --output out/paper [--episodes N] [--workers N] [--dry-run]
# Runs go to OUT/runs/<method>/<cell>/eval_info.json (cells already done are skipped: a stopped suite resumes);
# the report (report.md, table3.png, table4.png, figure6.png) to OUT. docs/evaluation.md#the-paper-suite says how
# long it takes. Decision times are comparable only from --workers 1 runs (the default here).
episodes: 100  # the paper's test cases per task (section 4.3)
workers: 1
seed: 1000000  # held-out seeds start here
cells:
  - {task: grasp}
  - {task: path_planning}
  - {task: dynamic_obstacles}
  # Table 4: 380 / 680 / 980 steps per episode
  - {task: delayed_reach, delay_s: 30}
  - {task: delayed_reach, delay_s: 60}
  - {task: delayed_reach, delay_s: 90}
methods:
  - {target: pid}        # armdata/baselines/pid.py (the paper's PID control)
  - {target: fuzzy}      # armdata/baselines/fuzzy.py (fuzzy control)
  - {target: qlearning}  # armdata/baselines/qlearning.py, pretrained/baselines/qlearning_<task>.npz
  - {target: expert}     # the scripted expert (privileged: reads the simulator's scene); an extra row
  # Ours (the paper's "DQL (with Transformer-XL)" row): the shipped policy folders, each alone (no shield).
  - {target: pretrained/grasp, tasks: [grasp], name: txl_grasp, label: "TXL (pretrained, alone)"}
  - {target: pretrained/path_planning, tasks: [path_planning], args: [--policy.shield=false],
     name: txl_path_planning, label: "TXL (pretrained, alone)"}
  - {target: pretrained/dynamic_obstacles, tasks: [dynamic_obstacles], args: [--policy.shield=false],
     name: txl_dynamic_obstacles, label: "TXL (pretrained, alone)"}
  # The same folders acting as their recipes do, through the collision shield (docs/policy.md#shield): a
  # hand-written check of each command against the obstacles the state shows, moving ones where they are heading.
  - {target: pretrained/path_planning, tasks: [path_planning], name: txl_path_planning_shielded,
     label: "TXL (pretrained, shielded)"}
  - {target: pretrained/dynamic_obstacles, tasks: [dynamic_obstacles], name: txl_dynamic_obstacles_shielded,
     label: "TXL (pretrained, shielded)"}
  - {target: pretrained/delayed_reach, tasks: [delayed_reach], name: txl_delayed_reach,
     label: "TXL (pretrained, alone)"}
  # Ours fine-tuned as a DQN (`armdata finetune`, pretrained/README.md#fine-tuned-as-a-dqn-finetuned), alone.
  - {target: pretrained/finetuned/grasp, tasks: [grasp], name: txl_dqn_grasp, family: txl,
     label: "TXL + DQN (fine-tuned, alone)"}  # 6,016 env steps
  - {target: pretrained/finetuned/path_planning, tasks: [path_planning], name: txl_dqn_path_planning, family: txl,
     label: "TXL + DQN (fine-tuned, alone)"}  # 20,032 env steps
  - {target: pretrained/finetuned/dynamic_obstacles, tasks: [dynamic_obstacles], args: [--policy.shield=false],
     name: txl_dqn_dynamic_obstacles, family: txl, label: "TXL + DQN (fine-tuned, alone)"}  # 50,048 env steps
  - {target: pretrained/finetuned/delayed_reach, tasks: [delayed_reach], name: txl_dqn_delayed_reach, family: txl,
     label: "TXL + DQN (fine-tuned, alone)"}  # 10,048 env steps at 30 s
  # ... and as saved: fine-tuned acting through the collision shield (recipes/finetune_dynamic_obstacles.yaml)
  - {target: pretrained/finetuned/dynamic_obstacles, tasks: [dynamic_obstacles], name: txl_dqn_dynamic_obstacles_shielded,
     family: txl, label: "TXL + DQN (fine-tuned, shielded)"}
  # The memoryless MLP DQN baseline (issue 38's, `armdata finetune --init=mlp`, 10,000 env steps from scratch per
  # task; pretrained/README.md).
  - {target: pretrained/baselines/mlp_dqn_grasp, tasks: [grasp], name: mlp_dqn_grasp, family: mlp_dqn,
     label: "MLP DQN (10,000 env steps)"}
  - {target: pretrained/baselines/mlp_dqn_path_planning, tasks: [path_planning], name: mlp_dqn_path_planning, family: mlp_dqn,
     label: "MLP DQN (10,000 env steps)"}
  - {target: pretrained/baselines/mlp_dqn_delayed_reach, tasks: [delayed_reach], name: mlp_dqn_delayed_reach, family: mlp_dqn,
     label: "MLP DQN (10,000 env steps)"}
  - {target: pretrained/baselines/mlp_dqn_dynamic_obstacles, tasks: [dynamic_obstacles], name: mlp_dqn_dynamic_obstacles,
     family: mlp_dqn, label: "MLP DQN (10,000 env steps)"}
