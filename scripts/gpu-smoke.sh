#!/usr/bin/env bash
# GPU smoke of `train.device: cuda` (issue 26): the `paper` config's training step on one GPU in fp32 and
# bf16 (20 timed steps each, after a warm-up round; the crate exchange's share of a step; peak GPU memory),
# then a 5-step `rsdfm train` and an `rsdfm eval` on the GPU, so the trainer's and the evaluation's device
# paths run end to end. Sized for < 5 minutes on one H100.
#
#   Through the device tool (from the repository root, the extension built here carried along):
#     run(command="OUT=$OUT scripts/gpu-smoke.sh", carry=["python/rsdfm/_codec.cpython-311-x86_64-linux-gnu.so"],
#         timeout_s=420)
#   Anywhere else: OUT=some/dir scripts/gpu-smoke.sh
#
# Writes under $OUT: environment.txt (GPU, driver, torch), bench-step.json (the `rsdfm bench step`
# results), bench-step.txt (its table), train/ (the 5-step run), eval.json. Commit them as
# docs/gpu-smoke/ with the date and the device's name.
set -euo pipefail

: "${OUT:?set OUT to the folder the results go to}"
PYTHON=${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
export PYTHONPATH=$PWD/python${PYTHONPATH:+:$PYTHONPATH}
rsdfm() { "$PYTHON" -m rsdfm.cli "$@"; }
mkdir -p "$OUT"

{
    date -u +%FT%TZ
    git rev-parse HEAD 2>/dev/null || true
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
    "$PYTHON" -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda,
        "available", torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")'
} | tee "$OUT/environment.txt"

# 2 timed rounds × 10 steps per precision (+ a warm-up round and a profiled round): ~80 steps in all.
rsdfm bench step --config paper --device cuda --precision fp32 bf16 --steps 10 --rounds 2 --threads 4 \
    --json "$OUT/bench-step.json" | tee "$OUT/bench-step.txt"

rsdfm train --config tiny-tasks --data fixtures/airco-tiny --out "$OUT/train" --device cuda \
    --set train.max_steps=5 --set train.val_max_batches=2 --set train.checkpoint_every_steps=0
rsdfm eval --checkpoint "$OUT/train/checkpoints/last.pt" --data fixtures/airco-tiny --device cuda \
    --max-samples 4 --json "$OUT/eval.json" --quiet
rm -f "$OUT"/train/checkpoints/*.pt  # the weights of a 5-step run are not worth bringing back
echo "gpu smoke done: $OUT"
