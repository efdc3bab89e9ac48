#!/usr/bin/env bash
# tools/onednn/fetch.sh [DIR] [--debian]: fetch oneDNN's CPU library for `vla-bench gemm`'s oneDNN
# column and print the VLA_BENCH_ONEDNN line to use. Nothing is installed system-wide.
#
# Default: PyPI's `onednn-cpu-gomp` wheel (oneDNN 3.2.0, CPU only, GNU OpenMP; needs only libgomp,
# libstdc++ and libc), unpacked with Python's zipfile into DIR (default /work/onednn):
#   DIR/libdnnl.so.3
# --debian: Debian's `libdnnl2` (oneDNN 2.6.3) via `apt-get download` + `dpkg-deb -x` instead:
#   DIR/debian/usr/lib/x86_64-linux-gnu/libdnnl.so.2 (it also needs libOpenCL.so.1 to load:
#   `apt-get install ocl-icd-libopencl1`, root).
# Not PyPI's plain `onednn` wheel (2026.x): a SYCL build that needs Intel's compiler runtime
# (libsycl, libsvml, libimf, libintlc) and TBB besides.
set -euo pipefail
dir=${1:-/work/onednn}
mode=${2:-pypi}
[ "${1:-}" = --debian ] && { dir=/work/onednn; mode=--debian; }
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
chmod 755 "$tmp"; chown _apt "$tmp" 2>/dev/null || true   # apt-get download writes as its _apt user
if [ "$mode" = --debian ]; then
  (cd "$tmp" && apt-get download libdnnl2 >/dev/null)
  dpkg-deb -x "$tmp"/libdnnl2_*.deb "$dir/debian"
  lib=$(ls "$dir"/debian/usr/lib/*/libdnnl.so.2)
else
  python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$tmp" 'onednn-cpu-gomp==2023.2.0'
  python3 - "$tmp" "$dir" <<'PY'
import glob, os, sys, zipfile
tmp, out = sys.argv[1], sys.argv[2]
(whl,) = glob.glob(os.path.join(tmp, "onednn_cpu_gomp-*.whl"))
with zipfile.ZipFile(whl) as z:
    for name in z.namelist():
        base = os.path.basename(name)
        if base in ("libdnnl.so.3", "LICENSE") and "/data/" in name:
            with z.open(name) as src, open(os.path.join(out, base), "wb") as dst:
                dst.write(src.read())
os.chmod(os.path.join(out, "libdnnl.so.3"), 0o755)
PY
  lib=$dir/libdnnl.so.3
fi
# The two symbols the bench calls must be there.
if command -v nm >/dev/null; then
  nm -D --defined-only "$lib" >"$tmp/symbols"
  for sym in dnnl_sgemm dnnl_gemm_bf16bf16f32; do
    grep -q " T $sym\$" "$tmp/symbols" || { echo "fetch.sh: $lib has no $sym" >&2; exit 1; }
  done
fi
echo "export VLA_BENCH_ONEDNN=$lib"
