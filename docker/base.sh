#!/usr/bin/env bash
# The base image, made from Debian's packages alone (no container registry needed):
# debootstrap --variant=minbase bookworm, plus ca-certificates and python3 (the robot-client
# image runs Python; the server image copies only the few files it needs out of this one),
# then `docker import`. Cached by tag: a second run does nothing while the tag exists.
#   docker/base.sh                 # -> vla-base:bookworm-1 (prints the tag)
#   FORCE=1 docker/base.sh         # make it again
#   VLA_BASE_TAG=... DEBIAN_MIRROR=http://... docker/base.sh
# Needs root (debootstrap chroots) and installs debootstrap with apt-get when it is missing.
# Bump the tag's suffix whenever the package list below changes.
set -euo pipefail
tag=${VLA_BASE_TAG:-vla-base:bookworm-1}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
packages=ca-certificates,python3

if [ -z "${FORCE:-}" ] && docker image inspect "$tag" >/dev/null 2>&1; then
  echo "base: $tag (cached)" >&2
  echo "$tag"
  exit 0
fi

sudo=
[ "$(id -u)" = 0 ] || sudo="sudo -n"
if ! command -v debootstrap >/dev/null 2>&1; then
  echo "base: installing debootstrap" >&2
  log=$(mktemp)
  { timeout 180 $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive timeout 300 $sudo apt-get install -y -qq debootstrap; } >"$log" 2>&1 \
    || { tail -n 20 "$log" >&2; rm -f "$log"; echo "base: cannot install debootstrap" >&2; exit 1; }
  rm -f "$log"
fi

t0=$SECONDS
dir=$(mktemp -d "${TMPDIR:-/tmp}/vla-base.XXXXXX")
trap '$sudo rm -rf "$dir"' EXIT
echo "base: debootstrap bookworm ($packages) from $mirror" >&2
timeout 900 $sudo debootstrap --variant=minbase --include="$packages" bookworm "$dir/root" "$mirror" >"$dir/log" 2>&1 || {
  tail -n 30 "$dir/log" >&2
  exit 1
}
# What an image never needs: package caches and lists, docs, man pages, translations.
$sudo rm -rf "$dir"/root/var/cache/apt/*.bin "$dir"/root/var/cache/apt/archives/*.deb "$dir"/root/var/lib/apt/lists/* \
  "$dir"/root/usr/share/doc "$dir"/root/usr/share/man "$dir"/root/usr/share/info "$dir"/root/usr/share/locale \
  "$dir"/root/var/log/* "$dir"/root/tmp/* 2>/dev/null || true
$sudo tar -C "$dir/root" --numeric-owner -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["/bin/bash"]' \
  --message "debootstrap --variant=minbase --include=$packages bookworm" - "$tag" >/dev/null
echo "base: $tag made in $((SECONDS - t0)) s ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}'))" >&2
echo "$tag"
