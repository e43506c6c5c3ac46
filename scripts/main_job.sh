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
    echo "== evaluate: the pretrained $task policy alone on 10 held-out seeds (small default: expect little)"
    armdata eval "$OUT/policies/$task" --task "$task" --episodes 10 --workers 1 \
        --output "$OUT/eval/runs/txl_small/$task"
done
echo "== the paper's suite (recipes/eval_paper.yaml): PID, fuzzy, tabular Q, the expert and the shipped pretrained/"
echo "   folders on every cell of Tables 3 and 4, ${EVAL_EPISODES:-10} held-out episodes per cell (the full suite: 100)"
echo "   then the report (Tables 3 and 4, Figure 6) of every run under $OUT/eval/runs, the small policies' included"
armdata report --suite recipes/eval_paper.yaml --episodes "${EVAL_EPISODES:-10}" --output "$OUT/eval"
echo "== done: datasets in $OUT/datasets, policies in $OUT/policies, recording $OUT/grasp_episodes.rrd,"
echo "   report $OUT/eval/report.md"
