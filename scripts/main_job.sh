#!/usr/bin/env bash
# The main job on a small default, end to end. Outputs go to out/ (datasets under out/datasets/).
# Every step is an `armdata` command a user can run alone; sizes here are small so the whole job takes minutes.
set -euo pipefail
# Sizes (environment variables; tests/test_main_job.py runs it tiny): EPISODES per dataset, EPOCHS of
# pretraining, FT_STEPS online env steps of fine-tuning (FT_ARGS: more `armdata finetune` fields for both runs),
# EVAL_EPISODES held-out episodes per evaluated cell, EXPERT_EPISODES seeds per task for the experts' check.
OUT="${OUT:-out}"
EPISODES="${EPISODES:-30}"
EPOCHS="${EPOCHS:-15}"
FT_STEPS="${FT_STEPS:-2000}"
EVAL_EPISODES="${EVAL_EPISODES:-10}"
EXPERT_EPISODES="${EXPERT_EPISODES:-20}"
mkdir -p "$OUT"
echo "== scripted experts: success over $EXPERT_EPISODES seeds per task"
armdata experts --episodes "$EXPERT_EPISODES"
for task in grasp path_planning dynamic_obstacles delayed_reach; do
    echo "== build the $task dataset ($EPISODES episodes; validated as part of the build)"
    armdata build "recipes/$task.yaml" --episodes="$EPISODES" --root="$OUT/datasets/$task" --overwrite=true
done
echo "== inspect: raw vs cleaned sensors (box plots, paper Figure 1)"
armdata inspect "$OUT/datasets/grasp" --out="$OUT/inspect/grasp"
echo "== view: a rerun recording of two episodes (open with: rerun $OUT/grasp_episodes.rrd)"
armdata view "$OUT/datasets/grasp" --episode 0 --episode 1 --save "$OUT/grasp_episodes.rrd"
for task in grasp path_planning; do
    echo "== pretrain the Transformer-XL policy on $task"
    armdata pretrain "recipes/pretrain_$task.yaml" --dataset="$OUT/datasets/$task" --output="$OUT/policies/$task" \
        --epochs="$EPOCHS"
done
for task in grasp path_planning; do
    echo "== evaluate: the pretrained $task policy alone on $EVAL_EPISODES held-out seeds (small default: expect little)"
    armdata eval "$OUT/policies/$task" --task "$task" --episodes "$EVAL_EPISODES" --workers 1 \
        --output "$OUT/eval/runs/txl_small/$task"
done
echo "== fine-tune the grasp policy as a DQN online ($FT_STEPS env steps; its Q starts at the pretrained commands)"
armdata finetune recipes/finetune_grasp.yaml --policy="$OUT/policies/grasp" --env_steps="$FT_STEPS" \
    --eval_every="$FT_STEPS" --eval_episodes="$EVAL_EPISODES" ${FT_ARGS:-} --output="$OUT/tuned/grasp"
echo "== the memoryless MLP DQN baseline on grasp, the same env steps from scratch (uniform epsilon from 1)"
armdata finetune recipes/finetune_grasp.yaml --policy="$OUT/policies/grasp" --init=mlp --explore=uniform \
    --eps_start=1.0 --eps_end=0.05 --demo_episodes=0 --demo_ratio=0 --env_steps="$FT_STEPS" \
    --eval_every="$FT_STEPS" --eval_episodes="$EVAL_EPISODES" ${FT_ARGS:-} --output="$OUT/tuned/mlp_dqn_grasp"
for folder in tuned/grasp tuned/mlp_dqn_grasp; do
    echo "== evaluate $OUT/$folder on $EVAL_EPISODES held-out seeds"
    armdata eval "$OUT/$folder" --task grasp --episodes "$EVAL_EPISODES" --workers 1 --output "$OUT/eval/runs/${folder//\//_}/grasp"
done
echo "== the paper's suite (recipes/eval_paper.yaml): PID, fuzzy, tabular Q, the expert and the shipped pretrained/"
echo "   folders on every cell of Tables 3 and 4, $EVAL_EPISODES held-out episodes per cell (the full suite: 100)"
echo "   then the report (Tables 3 and 4, Figure 6) of every run under $OUT/eval/runs, the small policies' included"
armdata report --suite recipes/eval_paper.yaml --episodes "$EVAL_EPISODES" --output "$OUT/eval"
echo "== done: datasets in $OUT/datasets, policies in $OUT/policies and $OUT/tuned, recording $OUT/grasp_episodes.rrd,"
echo "   report $OUT/eval/report.md"
