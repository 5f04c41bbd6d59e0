#!/usr/bin/env bash
# The CUDA build's check (issue 9), for a machine with an NVIDIA GPU: the policy benchmark on
# the CPU and on the GPU with the same cells, then a short policy training and an evaluation on
# the GPU end to end, a short dynamics-model training on the GPU and DynaGuide's guided chunk
# (the guidance gradient) timed on both devices. Everything it measures goes to stdout as
# markdown. Sized for about 5 minutes on an H100 after the build (not yet timed on one).
#
# Usage: scripts/cuda_check.sh [DISCO]
#   DISCO: a `disco` built with `--features cuda` (default: build target/release/disco here,
#   which needs cargo, the crates and the prebuilt LLVM that burn's CUDA backend links: see the
#   README's "GPU build"; a GPU machine without them takes a binary built elsewhere with
#   `cargo build --release --locked -p disco --features cuda`).
# Environment: DISCO_CHECK_DEVICE (default `cuda`; `cuda:N` for another GPU, `cpu` to rehearse
# the script on a machine without one).
#
# At run time the binary loads the NVIDIA driver's libcuda; kernels are compiled to PTX when
# first used, so the first GPU cells include that compilation: the benchmark's warm-up call
# absorbs it, the training's first updates do not.
set -euo pipefail
cd "$(dirname "$0")/.."
gpu=${DISCO_CHECK_DEVICE:-cuda}
disco=${1:-}
if [ -z "$disco" ]; then
  cargo build --release --locked -p disco --features cuda
  disco=target/release/disco
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# `disco report` draws with DejaVu Sans: where the system has none, matplotlib's copy will do.
if [ -z "${DISCO_FONT:-}" ] && ! ls /usr/share/fonts/*/DejaVuSans.ttf /usr/share/fonts/*/*/DejaVuSans.ttf >/dev/null 2>&1; then
  DISCO_FONT=$(python3 -c 'import matplotlib, os; print(os.path.join(matplotlib.get_data_path(), "fonts/ttf/DejaVuSans.ttf"))' 2>/dev/null || true)
  export DISCO_FONT
fi

section() { printf '\n## %s\n\n' "$*"; }
timed() { # Runs "$@", then prints its wall time.
  local t0=$SECONDS
  "$@"
  printf '\nwall: %d s\n' $((SECONDS - t0))
}

section "machine"
echo "disco: $disco ($("$disco" --version))"
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=index,name,memory.total,driver_version --format=csv,noheader
fi

# The same cells on both devices: DDIM-10 chunks at batch 1 and 64 and a training update at
# 256, for the cpu and the paper U-Net.
for device in cpu "$gpu"; do
  section "disco --device $device bench policy"
  timed "$disco" --device "$device" bench policy --preset cpu,paper --batch 1,64 \
    --train-batch 256 --repeats 3
done

section "disco play (CPU: the simulator)"
timed "$disco" play --out "$work/play" --episodes 24 --heldout 0.25 --goal-examples 2 --seed 0

section "disco --device $gpu train policy (cpu preset, 300 updates of 256)"
timed "$disco" --device "$gpu" train policy --data "$work/play" --out "$work/policy" \
  --steps 300 --batch-size 256
echo
echo "metrics (every logged line):"
cat "$work/policy/metrics.jsonl"

section "disco --device $gpu eval (drawer_open, 16 full episodes of 200 steps, 16 envs)"
timed "$disco" --device "$gpu" eval --policy "$work/policy" --task drawer_open --early-stop none \
  --episodes 16 --horizon 200 --parallel-envs 16 --out "$work/eval"
"$disco" report "$work/eval" --out "$work/report" >/dev/null
cat "$work/report/report.md"

section "disco --device $gpu train dynamics (cpu preset, 300 updates of 64)"
timed "$disco" --device "$gpu" train dynamics --data "$work/play" --out "$work/dynamics" \
  --steps 300
echo
echo "metrics (every logged line):"
cat "$work/dynamics/metrics.jsonl"

# The same guided chunks on both devices (the policy and the dynamics model trained above):
# the U-Net, the dynamics model's forward and its backward to the chunk per denoising call.
for device in cpu "$gpu"; do
  section "disco --device $device bench guidance (door_left, batch 1 and 50, M = 1 and 4)"
  timed "$disco" --device "$device" bench guidance --policy "$work/policy" \
    --guide "$work/dynamics" --examples "$work/play" --task door_left --batch 1,50 \
    --repeats 1,4 --timing-repeats 3
done
