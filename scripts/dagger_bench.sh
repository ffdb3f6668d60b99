#!/usr/bin/env bash
# DAgger rounds 0, 1 and 2 on the default demo, once per training seed (default: seeds 0 and 1). Per seed:
# train round 0 with [train] (that seed), then `pipeline rounds`: round k collects on the 87 training
# episodes with round k-1's checkpoint (beta = 0.9 ** k, StreamVLN's defaults), trains on the augmented
# corpus plus every collected round, and evaluates closed loop (`chain`) on the val_unseen split of the demo
# with 5 more unseen houses (136 episodes; the training episodes are byte-identical to the default demo's),
# with the stop and random baselines on the same episodes. Then `pipeline bench dagger` merges the seeds:
# SR / SPL / NE / STOP with 95% intervals, round k minus round 0 in SR on the same episodes, the step-0
# accuracy intact and with the grids swapped, and the mean over seeds. It also times collection against
# eval of the same checkpoint on the same training episodes. Usage: bash scripts/dagger_bench.sh [SEEDS...].
# About 40 minutes per seed on 2 cores. Environment: EPISODES=N evaluates the first N val_unseen
# episodes only (0: all 136).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
. .venv/bin/activate
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 RAY_USAGE_STATS_ENABLED=0
seeds=${*:-0 1}
root=out/dagger_bench
data=data/demo_val/datasets/R2R_VLNCE_synthetic
scenes=data/demo_val/scene_datasets
m=manifests/demo.toml
if [ ! -f out/demo/augment/manifest.json ]; then
  pipeline demo --out data/demo
  pipeline run convert $m -j 2
  pipeline run augment $m
fi
[ -d $data ] || pipeline demo --out data/demo_val --unseen-scenes 5 --val-seen-paths 4
evalset=(--set "eval.episodes=\"$data\"" --set "eval.scenes=\"$scenes\"" --set "eval.limit=${EPISODES:-0}"
  --set 'eval.policies=["checkpoint","stop","random"]' --set eval.maps=0)
for seed in $seeds; do
  out=$root/seed-$seed
  pipeline run train $m --json --set train.seed="$seed" --set "train.out=\"$out/round-0/train\"" > /dev/null
  pipeline rounds $m -j 2 "${evalset[@]}" --set train.seed="$seed" --set dagger.seed="$seed" \
    --set "dagger.checkpoint=\"$out/round-0/train\"" --set "dagger.rounds_out=\"$out\""
done
# Collection against eval of the same checkpoint on the same (training) episodes, both -j 2.
first=${seeds%% *}
t0=$(date +%s)
pipeline run eval $m -j 2 --json --set eval.split=train --set 'eval.policies=["checkpoint"]' --set eval.maps=0 \
  --set eval.offline_limit=1 \
  --set "eval.checkpoint=\"$root/seed-$first/round-0/train\"" --set "eval.out=\"$root/eval_train\"" > /dev/null
t1=$(date +%s)
python - "$root/seed-$first/rounds.json" $((t1 - t0)) <<'PY' | tee $root/collect_vs_eval.txt
import json, sys
collect = json.load(open(sys.argv[1]))["rounds"][1]["collected"]
ev = float(sys.argv[2])
print(f"round-1 collection on {collect['episodes']} training episodes: {collect['seconds']:.0f} s; eval of the same "
      f"checkpoint on them: {ev:.0f} s; ratio {collect['seconds'] / ev:.2f}")
PY
pipeline bench dagger $root | tee $root/bench.md
