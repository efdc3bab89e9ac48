#!/usr/bin/env bash
# Issue 9's GPU figures in one device call: `vla-bench` on the GPU beside PyTorch eager
# on the same GPU and checkpoint.
#
# Here (the CPU machine), once:
#   tools/cuda/build-check.sh                       # --features cuda binary, ~17 min cold
#   tools/cuda/gpu-bench.sh --stage                 # .gpu/{vla-bench,vla-serve}.xz (git-ignored): stripped, xz
# (stripped each is ~62 MB, over the 64 MiB a device call carries with the tree; xz makes it ~10 MB).
# Then one device call (`run`, carry [".gpu"], timeout ~540 s):
#   bash tools/cuda/gpu-bench.sh
# It writes every JSON line to $OUT/gpu-bench.jsonl (and stdout) and a GPU description to
# $OUT/gpu.txt. The device image has PyTorch, transformers, timm and CUDA 13's pip libraries
# (cuBLAS, cudart, cuRAND, NVRTC) but no cargo, so the binary is built here and carried.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/../.." && pwd)
cd "$REPO"

if [[ ${1:-} == --stage ]]; then
  mkdir -p .gpu
  grep -qxF '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >> .git/info/exclude
  for b in vla-bench vla-serve; do
    strip -o .gpu/$b.tmp "${CARGO_TARGET_DIR:-/work/target-cuda}/release/$b"
    xz -T2 -6 -c .gpu/$b.tmp > .gpu/$b.xz
    rm .gpu/$b.tmp
  done
  ls -l .gpu/*.xz
  exit 0
fi

OUT=${OUT:-/tmp/gpu-bench-out}
mkdir -p "$OUT"
# CUDA 13's shared libraries from the pip wheels beside PyTorch (libcudart.so.13, libcublas.so.13,
# libcurand.so.10, libnvrtc.so.13); the driver gives libcuda.so.1.
libs=$(python3 - <<'EOF'
import glob, os, nvidia
dirs = set()
for root in nvidia.__path__:
    for f in glob.glob(os.path.join(root, "**", "lib*.so*"), recursive=True):
        dirs.add(os.path.dirname(f))
print(":".join(sorted(dirs)))
EOF
)
export LD_LIBRARY_PATH=$libs:${LD_LIBRARY_PATH:-}
for b in vla-bench vla-serve; do
  python3 -c "import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], 'wb'))" .gpu/$b.xz /tmp/$b
  chmod +x /tmp/$b
done
bin=/tmp/vla-bench
missing=$(ldd "$bin" | grep 'not found' || true)
[[ -z $missing ]] || { echo "gpu-bench: libraries not found on this machine: $missing" | tee "$OUT/gpu-bench.jsonl"; exit 1; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv; python3 -c "import torch; print('torch', torch.__version__)"; } > "$OUT/gpu.txt" 2>&1 || true
cat "$OUT/gpu.txt"

log=$OUT/gpu-bench.jsonl
: > "$log"
run() { echo "# $*" | tee -a "$log"; timeout "${STEP_TIMEOUT:-240}" "$bin" "$@" --device cuda --torch 2>&1 | tee -a "$log"; }
# The bench-size policy in bf16 (the checkpoints' dtype) and f32, then the 7B layer width.
run oft --dtype bf16 --iters 10 --warmup 3 || true
run oft --dtype f32 --iters 10 --warmup 3 || true
/tmp/vla-serve synth openvla-oft --size 7b-width --out /tmp/oft-7b-width >/dev/null 2>&1 \
  && run oft --checkpoint /tmp/oft-7b-width --dtype bf16 --iters 10 --warmup 3 || true
run gemm --dtype bf16 --iters 20 --warmup 5 || true
