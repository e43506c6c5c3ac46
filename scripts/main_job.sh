#!/usr/bin/env bash
# The main job on a small default, end to end. Outputs go to out/ (datasets under out/datasets/).
# Every step is an `armdata` command a user can run alone; sizes here are small so the whole job takes minutes.
set -euo pipefail
OUT="${OUT:-out}"
EPISODES="${EPISODES:-30}"
mkdir -p "$OUT"
echo "== scripted experts: success over 20 seeds per task"
armdata experts --episodes 20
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
        --epochs="${EPOCHS:-15}"
done
for task in grasp path_planning; do
    echo "== closed loop: the pretrained $task policy alone on 10 held-out seeds (small default: expect little)"
    python -m policies.txl.closed_loop --policy="$OUT/policies/$task" --episodes=10 --json="$OUT/policies/$task/closed_loop.json"
done
for task in grasp path_planning path_planning_ensemble; do  # what the full recipes reach (pretrained/README.md), next to the small default
    echo "== closed loop: the shipped pretrained/$task folder alone on 10 held-out seeds"
    python -m policies.txl.closed_loop --policy="pretrained/$task" --episodes=10 --policy.shield=false
done
echo "== done: datasets in $OUT/datasets, policies in $OUT/policies, recording $OUT/grasp_episodes.rrd"
