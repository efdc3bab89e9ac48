#!/usr/bin/env bash
# Builds the images from what this machine already has, with nothing pulled and nothing compiled
# in the image: the base from docker/base.sh (Debian's packages), the binary from the host's
# `cargo build --release -p vla-serve`. Works with the legacy builder (no buildx needed).
#   docker/image.sh server [BINARY]   # -> vla-serve:local  (docker/Dockerfile --target prebuilt, BLAS=none)
#   docker/image.sh robot             # -> vla-robot:local  (docker/robot/Dockerfile: clients/python + grpcio)
# Env: VLA_SERVE_TAG, VLA_ROBOT_TAG, VLA_BASE_TAG (see base.sh). Prints the tag it built.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
what=${1:?usage: docker/image.sh server [BINARY] | robot}
base=$("$root/docker/base.sh")
ctx=$(mktemp -d "${TMPDIR:-/tmp}/vla-image.XXXXXX")
trap 'rm -rf "$ctx"' EXIT
t0=$SECONDS
# The image a tag named before this build: removed after it when the build replaced it.
old_of() { docker image inspect -f '{{.Id}}' "$1" 2>/dev/null || true; }
drop_old() { # tag old-id
  local now
  now=$(old_of "$1")
  if [ -n "$2" ] && [ "$2" != "$now" ]; then docker rmi "$2" >/dev/null 2>&1 || true; fi
}
case $what in
server)
  tag=${VLA_SERVE_TAG:-vla-serve:local}
  old=$(old_of "$tag")
  bin=${2:-$root/target/release/vla-serve}
  [ -x "$bin" ] || { echo "image: no $bin (cargo build --release -p vla-serve first)" >&2; exit 1; }
  mkdir -p "$ctx/prebuilt"
  cp "$bin" "$ctx/prebuilt/vla-serve"
  cc -O2 -static -s -o "$ctx/prebuilt/vla-healthcheck" "$root/docker/healthcheck.c"
  cp -r "$root/configs" "$ctx/configs"
  docker build -q -f "$root/docker/Dockerfile" --target prebuilt \
    --build-arg BASE="$base" --build-arg BLAS_IMAGE="$base" --build-arg BLAS=none -t "$tag" "$ctx" >&2
  ;;
robot)
  tag=${VLA_ROBOT_TAG:-vla-robot:local}
  old=$(old_of "$tag")
  # grpcio + grpcio-tools for the base's Python 3.11, fetched by the host's pip (which has this
  # machine's certificates), unpacked into the context: the image build needs no network.
  timeout 300 python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore --no-compile --target "$ctx/pylib" \
    --only-binary=:all: --implementation cp --python-version 3.11 --abi cp311 \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    grpcio==1.86.1 grpcio-tools==1.86.0 >&2
  mkdir -p "$ctx/clients"
  cp -r "$root/proto" "$ctx/proto"
  cp -r "$root/clients/python" "$ctx/clients/python"
  cp "$root/docker/robot/robot.py" "$ctx/robot.py"
  find "$ctx" -name __pycache__ -prune -exec rm -rf {} +
  docker build -q -f "$root/docker/robot/Dockerfile" --build-arg BASE="$base" -t "$tag" "$ctx" >&2
  ;;
*)
  echo "usage: docker/image.sh server [BINARY] | robot" >&2
  exit 2
  ;;
esac
drop_old "$tag" "$old"
echo "image: $tag built in $((SECONDS - t0)) s ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}'))" >&2
echo "$tag"
