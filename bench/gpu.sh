#!/usr/bin/env bash
# The measurements for the first GPU this project is lent, in one run of under 8 minutes on
# one H100, ending with a summary table to paste into bench/RESULTS.md:
#   1. bench/model_step.py --gpu: videos/s and MFU of the training step at several batches (bf16);
#   2. bench/train_throughput.py: end-to-end vs step-only, streaming and --cache device;
#   3. bench/memory.py: the compiled step's memory on the device, remat off and on;
#   4. a 200-step paper-preset bf16 training run (--cache device): does the loss descend?
# Every stage has its own time limit, so a slow one cannot take the others' time; a stage
# that fails or runs out says so in the table and the rest go on.
#
#   bench/gpu.sh [--dry-run] [OUT_DIR]
#
# OUT_DIR (default $OUT, else a temp dir) receives each stage's log and summary.txt.
# --dry-run: on CPU, tiny preset, a few steps: the same stages and table, so that a test
# (tests/test_bench.py) keeps the script working where no GPU is lent.
set -uo pipefail

DRY=0
if [[ "${1:-}" == "--dry-run" ]]; then DRY=1; shift; fi
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT_DIR="${1:-${OUT:-$(mktemp -d)}}"
mkdir -p "$OUT_DIR"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[[ -x "$PY" ]] || PY="$(command -v python3)"
export PYTHONPATH="$ROOT:$ROOT/bench${PYTHONPATH:+:$PYTHONPATH}"
# One compilation cache for every stage: the paper step compiled by stage 1 (batch 4) is the
# one stages 2 and 4 run.
export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-$OUT_DIR/jax_cache}"
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
DATA="$OUT_DIR/data"

if (( DRY )); then
  export JAX_PLATFORMS=cpu
  PRESET=tiny; PRECISION=float32; VARIANT=swin
  MODEL_STEP=(--cpu --presets tiny --variants swin --repeats 1)
  THROUGHPUT=(--steps 2 --windows 1 --warmup 1 --batch-size 1)
  MEMORY=(--preset tiny --variants swin --precisions float32 --batches 1)
  TRAIN_VIDEOS=4; TRAIN_EPOCHS=2; TRAIN_BATCH=1; TOP=128x72
  LIMITS=(60 120 120 120 120)
else
  PRESET=paper; PRECISION=bfloat16; VARIANT=maxvit
  MODEL_STEP=(--gpu --variants maxvit swin --batches 4 8 16 --repeats 10 --budget-s 70)
  THROUGHPUT=(--variant maxvit --steps 10 --windows 3 --warmup 2 --batch-size 4)
  MEMORY=(--preset paper --variants maxvit --precisions bfloat16 --batches 4 16)
  # 40 videos in batches of 4: 10 steps an epoch, 20 epochs = 200 steps.
  TRAIN_VIDEOS=40; TRAIN_EPOCHS=20; TRAIN_BATCH=4; TOP=448x252
  # data, model_step, train_throughput, memory, train_run: 450 s at most, under 8 minutes.
  LIMITS=(60 120 80 100 90)
fi

SUMMARY="$OUT_DIR/summary.txt"
: > "$SUMMARY"
note() { echo "$*" | tee -a "$SUMMARY"; }

# stage NAME LIMIT_S CMD...: runs CMD under a time limit into NAME.log; records how it ended.
stage() {
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  echo "== $name (limit ${limit} s): $*" >&2
  timeout --signal=KILL "$limit" "$@" > "$OUT_DIR/$name.log" 2>&1
  local rc=$?
  local how="ok"
  (( rc == 137 )) && how="TIMED OUT"
  (( rc != 0 && rc != 137 )) && how="FAILED (exit $rc)"
  echo "$name|$how|$(( SECONDS - t0 ))" >> "$OUT_DIR/stages.txt"
  tail -n 40 "$OUT_DIR/$name.log" >&2
  return 0
}

: > "$OUT_DIR/stages.txt"
START=$SECONDS
if (( ! DRY )) && command -v nvidia-smi > /dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT_DIR/gpu.txt"
fi

# Data for stages 2 and 4: simulated ball_single recordings, prepared at the model's size.
stage data "${LIMITS[0]}" "$PY" -c "
import sys
from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import data
from vot_jax.models import create_model
top = tuple(int(x) for x in '$TOP'.split('x'))
simulate_dataset('$DATA/raw', [get_subset('ball_single')], n_train=$TRAIN_VIDEOS, n_test=4,
                 seed=0, top_size=top, bottom_size=(160, 120), workers=8, progress=False)
size = create_model('$VARIANT', '$PRESET').image_size
data.build_if_missing('ball_single', image_size=size, data_dir='$DATA/prepared',
                      manual_dir='$DATA/raw')
"

stage model_step "${LIMITS[1]}" "$PY" "$ROOT/bench/model_step.py" "${MODEL_STEP[@]}"
stage train_throughput "${LIMITS[2]}" "$PY" "$ROOT/bench/train_throughput.py" \
  --preset "$PRESET" --precision "$PRECISION" --caches none device \
  --manual-dir "$DATA/raw" --data-dir "$DATA/prepared" "${THROUGHPUT[@]}"
stage memory "${LIMITS[3]}" "$PY" "$ROOT/bench/memory.py" "${MEMORY[@]}" \
  --jsonl "$OUT_DIR/memory.jsonl"
stage train_run "${LIMITS[4]}" "$PY" -m vot_jax.train --variant "$VARIANT" --preset "$PRESET" \
  --precision "$PRECISION" --subset ball_single --manual-dir "$DATA/raw" \
  --data-dir "$DATA/prepared" --workdir "$OUT_DIR/run" --epochs "$TRAIN_EPOCHS" \
  --batch-size "$TRAIN_BATCH" --cache device --log-every 1 --checkpoint-every 100000 \
  --no-progress

# The summary table, from the logs (a stage that did not finish shows what it got to).
note "# bench/gpu.sh$( (( DRY )) && echo ' --dry-run'): $(date -u '+%Y-%m-%d %H:%M UTC'), $(( SECONDS - START )) s"
[[ -f "$OUT_DIR/gpu.txt" ]] && note "gpu: $(cat "$OUT_DIR/gpu.txt")"
note ""
note "| stage | result | seconds |"
note "|---|---|---|"
while IFS='|' read -r name how secs; do note "| $name | $how | $secs |"; done < "$OUT_DIR/stages.txt"
note ""
note "model_step (videos/s, MFU):"
grep -E '^(machine|GPU|CPU|variant|maxvit|swin)' "$OUT_DIR/model_step.log" | sed 's/^/    /' | tee -a "$SUMMARY"
note "train_throughput (end-to-end vs step-only, host CPU s/step):"
grep -E '^  ' "$OUT_DIR/train_throughput.log" | sed 's/^/  /' | tee -a "$SUMMARY"
note "memory (GB per device):"
grep -E '^(variant|maxvit|swin|largest|  )' "$OUT_DIR/memory.log" | sed 's/^/    /' | tee -a "$SUMMARY"
note "train_run (loss, first and last 20 steps):"
"$PY" - "$OUT_DIR/run" <<'EOF' | tee -a "$SUMMARY"
import json, statistics, sys
from pathlib import Path
run = Path(sys.argv[1])
lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()] if (
    run / "metrics.jsonl").exists() else []
losses = [x["loss"] for x in lines if "loss" in x]
if len(losses) < 2:
  print(f"    only {len(losses)} steps logged: no verdict")
  sys.exit(0)
k = max(1, min(20, len(losses) // 4))
first, last = statistics.mean(losses[:k]), statistics.mean(losses[-k:])
result = json.loads((run / "result.json").read_text()) if (run / "result.json").exists() else {}
rates = [x["examples_per_sec"] for x in lines[1:] if "examples_per_sec" in x]  # not test-PE lines
rate = statistics.median(rates) if rates else 0
print(f"    {len(losses)} steps: mean loss of the first {k} {first:.1f}, of the last {k} "
      f"{last:.1f}: {'DESCENDS' if last < first else 'DOES NOT DESCEND'}; "
      f"median {rate:.1f} videos/s; test PE {result.get('pe', 'n/a')}")
EOF
