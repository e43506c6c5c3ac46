#!/usr/bin/env bash
# The main job on a small default, end to end. Outputs go to out/ (datasets under out/datasets/).
# Every step is an `armdata` command a user can run alone; sizes here are small so the whole job takes minutes.
set -euo pipefail
OUT="${OUT:-out}"
mkdir -p "$OUT"
echo "== scripted experts: success over 50 seeds per task"
armdata experts --episodes 50
for task in grasp path_planning dynamic_obstacles delayed_reach; do
    if [ -f "recipes/$task.yaml" ]; then
        echo "== build $task dataset"
        armdata build "recipes/$task.yaml" --episodes=30 --root="$OUT/datasets/$task" --overwrite=true
    fi
done
for task in grasp path_planning; do
    if [ -f "recipes/pretrain_$task.yaml" ] && [ -d "$OUT/datasets/$task" ]; then
        echo "== pretrain on $task"
        armdata pretrain "recipes/pretrain_$task.yaml" --dataset="$OUT/datasets/$task" --output="$OUT/policies/$task"
    fi
done
echo "== done: datasets in $OUT/datasets, policies in $OUT/policies"
