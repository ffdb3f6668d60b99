#!/usr/bin/env bash
# The first GPU run, prepared: one GPU, no network, under 8 minutes (the step limits add up to 7 min 50 s),
# one JSON with every number.
#
#   bash scripts/gpu_check.sh [OUT]           # OUT defaults to out/gpu_check; writes OUT/gpu_check.json
#   GPU_CHECK_DRY=1 bash scripts/gpu_check.sh  # the same steps, tiny, on the CPU (checks the script itself)
#
# Needs the project installed with a CUDA build of torch (.venv is used when present) and, for the
# habitat step, habitat-sim; nothing is downloaded. Steps, each under its own time limit (a step that
# fails or runs out of time is recorded with its exit code and log tail; the others still run):
#   env        torch / CUDA / device / bf16 support
#   bench      pipeline bench train: the real Qwen3-Embedding-0.6B architecture (random weights), bf16,
#              paper (~3,050 tokens) and compact (~1,170) layouts x sdpa / eager x checkpointing off / on
#   train      a short LoRA training of the random-weight 0.6B in bf16 on a small demo corpus, paper layout
#              (demo + convert + the model directory are prepared on the CPU while the bench runs)
#   habitat    pipeline doctor (renderer) and bench render --curve: habitat-sim on the GPU's EGL device
#              against the mesh backend, where habitat-sim imports
set -uo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
OUT=${1:-out/gpu_check}
DRY=${GPU_CHECK_DRY:-}
# GPU_CHECK_LIMIT_SCALE stretches every limit (a dry run on a slow or shared CPU: 10 by default there)
SCALE=${GPU_CHECK_LIMIT_SCALE:-$([ -n "$DRY" ] && echo 10 || echo 1)}
rm -rf "$OUT" && mkdir -p "$OUT"
: > "$OUT/steps.tsv"
T0=$(date +%s)

# step NAME LIMIT_S CMD...: stdout to OUT/NAME.json, stderr to OUT/NAME.log, "NAME rc seconds" recorded
step() {
    local name=$1 limit=$2 start rc
    shift 2
    start=$(date +%s)
    timeout --kill-after=10 "$((limit * SCALE))" "$@" > "$OUT/$name.json" 2> "$OUT/$name.log"
    rc=$?
    printf '%s\t%s\t%s\n' "$name" "$rc" "$(($(date +%s) - start))" >> "$OUT/steps.tsv"
}

if [ -n "$DRY" ]; then
    BENCH=(--device cpu --dtype fp32 --layers 1 --layouts compact --attention sdpa --checkpointing off
           --batch 1 --steps 1 --warmup 0 --timeout 120)
    MODEL=(--tiny) PRECISION=fp32 STEPS=2 BATCH=2 SIZES=2k POSES=4
else
    BENCH=(--device cuda --dtype bf16 --batch 8 --steps 3 --warmup 1 --timeout 45 --max-memory-gib 0)
    MODEL=(--dtype bfloat16) PRECISION=bf16 STEPS=30 BATCH=8 SIZES=20k,550k POSES=20
fi

step env 30 python - <<'EOF'
import json, torch
cuda = torch.cuda.is_available()
print(json.dumps({"torch": torch.__version__, "cuda": torch.version.cuda, "cuda_available": cuda,
                  "device": torch.cuda.get_device_name(0) if cuda else "cpu",
                  "memory_gib": round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1) if cuda else None,
                  "bf16": bool(cuda and torch.cuda.is_bf16_supported())}))
EOF

# CPU work for the training step, in the background while the GPU benchmark runs
(
    timeout $((100 * SCALE)) pipeline demo --out "$OUT/demo" --scenes 3 --episodes-per-scene 4 --json \
        > "$OUT/demo.json" 2> "$OUT/demo.log" &&
    timeout $((100 * SCALE)) pipeline run convert manifests/demo.toml -j 4 --json \
        --set "convert.episodes=\"$OUT/demo/datasets/R2R_VLNCE_synthetic\"" \
        --set "convert.scenes=\"$OUT/demo/scene_datasets\"" --set "convert.out=\"$OUT/convert\"" \
        > "$OUT/convert.json" 2> "$OUT/convert.log"
    echo "convert $?" > "$OUT/prep.rc"
) &
PREP=$!
(
    timeout $((200 * SCALE)) python -m solnav.train.qwen "$OUT/qwen3-0.6b-random" "${MODEL[@]}" > "$OUT/model.log" 2>&1
    echo "model $?" > "$OUT/model.rc"
) &
MODELJOB=$!

step bench 210 pipeline bench train "${BENCH[@]}" --json
wait "$PREP" "$MODELJOB"

step train 120 pipeline run train manifests/demo.toml --json \
    --set "train.data=[\"$OUT/convert\"]" --set "train.out=\"$OUT/train\"" \
    --set "train.model=\"$OUT/qwen3-0.6b-random\"" --set 'train.model_hub_id="Qwen/Qwen3-Embedding-0.6B"' \
    --set 'train.prompt={style = "paper"}' --set 'train.pooling="last_token"' --set 'train.head="linear"' \
    --set "train.precision=\"$PRECISION\"" --set "train.max_steps=$STEPS" --set "train.eval_steps=$STEPS" \
    --set "train.batch_size=$BATCH" --set 'train.max_length=4096' --set 'train.max_eval_samples=32' \
    --set 'train.length_stats_samples=32' --set 'train.logging_steps=5'

if python -c "import habitat_sim" 2> /dev/null; then
    step doctor 40 pipeline doctor --json
    step habitat 70 pipeline bench render --curve --sizes "$SIZES" --poses "$POSES" --json
else
    printf 'habitat\tskipped: habitat-sim not importable\t0\n' >> "$OUT/steps.tsv"
fi

python - "$OUT" "$(($(date +%s) - T0))" <<'EOF'
import json, sys
from pathlib import Path
out, total = Path(sys.argv[1]), int(sys.argv[2])
report = {"dry_run": bool(__import__("os").environ.get("GPU_CHECK_DRY")), "total_s": total, "steps": {}}
for line in (out / "steps.tsv").read_text().splitlines():
    name, rc, seconds = line.split("\t")
    entry = {"rc": rc, "seconds": int(seconds)}
    f = out / f"{name}.json"
    try:
        entry["result"] = json.loads(f.read_text()) if f.is_file() and f.stat().st_size else None
    except json.JSONDecodeError:
        entry["result"] = None
    if rc != "0":
        log = out / f"{name}.log"
        entry["log_tail"] = log.read_text(errors="replace").splitlines()[-15:] if log.is_file() else []
    report["steps"][name] = entry
for prep in ("prep.rc", "model.rc"):
    p = out / prep
    report[prep.split(".")[0]] = p.read_text().strip() if p.is_file() else "did not finish"
(out / "gpu_check.json").write_text(json.dumps(report, indent=2))
print(out / "gpu_check.json", f"{total} s")
EOF
