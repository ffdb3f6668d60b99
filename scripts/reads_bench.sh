#!/usr/bin/env bash
# What the demo checkpoint reads, and its closed loop on validation splits large enough for 95% intervals.
# The default demo's val_unseen split has 21 episodes: one episode moves SR by 5 points. This benchmark
# writes the same demo with more validation houses and paths (the training episodes are byte-identical, so
# the demo checkpoint is evaluated as trained), converts it, and runs closed-loop eval with `chain` on both
# validation splits: the checkpoint, the same checkpoint with the grids of every prompt swapped for another
# sample's or blanked, and the stop / random baselines on the same episodes (paired differences with 95%
# intervals in metrics.md). Eval's offline block adds the teacher-forced reading report (step-0 accuracy with
# each prompt part replaced). Usage: bash scripts/reads_bench.sh [CHECKPOINT] (default out/demo/train, made
# by scripts/demo.sh when missing). About an hour on 2 shared cores (the grids-blanked policy runs every episode to the step limit).
set -euo pipefail
cd "$(dirname "$0")/.."
checkpoint=${1:-out/demo/train}
if [ "$checkpoint" = out/demo/train ] && [ ! -f out/demo/train/adapter_model.safetensors ]; then
  bash scripts/demo.sh
fi
# shellcheck disable=SC1091
. .venv/bin/activate
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 RAY_USAGE_STATS_ENABLED=0
data=data/demo_val/datasets/R2R_VLNCE_synthetic
scenes=data/demo_val/scene_datasets
pipeline demo --out data/demo_val --unseen-scenes 5 --val-seen-paths 4
pipeline run convert manifests/demo.toml -j 2 --set convert.episodes=$data --set convert.scenes=$scenes \
  --set convert.out=out/demo_val/convert
policies='["checkpoint","checkpoint:grids_swapped","checkpoint:grids_blank","stop","random"]'
for split in val_unseen val_seen; do
  pipeline run eval manifests/demo.toml -j 2 --set eval.episodes=$data --set eval.scenes=$scenes \
    --set eval.offline=out/demo_val/convert --set eval.checkpoint="$checkpoint" --set eval.split=$split \
    --set "eval.policies=$policies" --set eval.out="out/demo_val/eval_$split"
done
cat out/demo_val/eval_val_unseen/metrics.md out/demo_val/eval_val_seen/metrics.md
