# CPU image of vla-serve: no shell, no package manager, runs as uid 10001.
#
# Two ways to build it (docker/README.md has the tested commands):
#  - compile inside the image (BuildKit, public base images; the default):
#      docker build -f docker/Dockerfile -t vla-serve .
#  - reuse a binary the host already built (`cargo build --release -p vla-serve`), on the base
#    that docker/base.sh makes from Debian's packages (no registry needed; the container test):
#      docker/image.sh server            # -> vla-serve:local (BLAS=none)
#    It assembles a small context (target/release/vla-serve, docker/healthcheck.c compiled
#    static, configs/) and builds `--target prebuilt` with BASE=BLAS_IMAGE=vla-base:bookworm-1.
#    That target is the first stages of this file, so the legacy builder (no buildx) stops there.
#
# Build arguments:
#   BASE        image the runtime files come from (glibc, libgcc, CA certificates): debian:bookworm-slim
#   RUST_IMAGE  compiler image of the default path: rust:1-bookworm
#   BLAS        mkl (default): Intel MKL from PyPI (~450 MB of libraries) serves every CPU Linear
#               and attention (VLA_SERVE_BLAS; BENCHMARKS.md: 1.9x -> 1.2x PyTorch's time in f32);
#               none: a slim image on candle's own GEMM (VLA_SERVE_BLAS unset). On AMD EPYC
#               (Zen 3) the default path (candle's GEMM, f32 weights in our AVX2 panels) beats MKL
#               in f32 (BENCHMARKS.md, sessions 5-7); to keep the MKL image on it, run it with
#               `-e VLA_SERVE_BLAS=off` (no such library: the server logs that and carries on).
#               An empty `-e VLA_SERVE_BLAS=` does not work: the CLI refuses an empty value.
#   BLAS_IMAGE  image with Python and pip that fetches MKL: python:3.11-slim-bookworm
#
# Contract: checkpoints under /models (read-only is fine; `hf://` downloads go to /models/hf
# when writable), config via VLA_SERVE_CONFIG or `--config`, REST :8000, gRPC :50051,
# runs as uid 10001, SIGTERM drains in-flight requests and exits 0. With `--read-only`, give it
# a tmpfs and point XDG_CACHE_HOME there (the demo checkpoint is synthesized into it).

ARG BASE=debian:bookworm-slim
ARG RUST_IMAGE=rust:1-bookworm
ARG BLAS_IMAGE=python:3.11-slim-bookworm
ARG BLAS=mkl

# 1. The BLAS libraries (with OpenMP's runtime, which MKL's GNU threading layer loads), or none.
FROM ${BLAS_IMAGE} AS blas
ARG BLAS
RUN mkdir -p /opt/blas \
 && if [ "$BLAS" = "mkl" ]; then \
      apt-get update && apt-get install -y --no-install-recommends libgomp1 && rm -rf /var/lib/apt/lists/* \
      && cp -L /usr/lib/x86_64-linux-gnu/libgomp.so.1 /opt/blas/ \
      && pip download --quiet --no-deps -d /tmp/w mkl==2026.2.2 \
      && python -m zipfile -e /tmp/w/mkl-*.whl /tmp/x \
      && cd /tmp/x/mkl-*.data/data/lib \
      && cp libmkl_rt.so.3 libmkl_core.so.3 libmkl_gnu_thread.so.3 libmkl_intel_lp64.so.3 \
            libmkl_def.so.3 libmkl_mc3.so.3 libmkl_avx2.so.3 libmkl_avx512.so.3 libmkl_avx10.so.3 /opt/blas/ \
      && rm -rf /tmp/w /tmp/x; \
    elif [ "$BLAS" != "none" ]; then echo "BLAS must be mkl or none, not '$BLAS'" >&2; exit 1; fi

# 2. The runtime's files out of the base: the dynamic loader, glibc, libgcc, CA certificates,
#    a passwd entry for uid 10001, and the directories the server writes or reads.
FROM ${BASE} AS rootfs
RUN set -eu; r=/rootfs; \
    mkdir -p $r/etc/ssl/certs $r/usr/local/bin $r/tmp $r/models $r/config $r/home/vla/.cache; \
    for lib in ld-linux-x86-64.so.2 libc.so.6 libm.so.6 libgcc_s.so.1 libdl.so.2 libpthread.so.0 librt.so.1; do \
      p=$(ldconfig -p | awk -v l="$lib" '$1 == l && /x86-64/ { print $NF; exit }'); \
      [ -n "$p" ] || { echo "no $lib in the base image" >&2; exit 1; }; \
      mkdir -p "$r$(dirname "$p")" && cp -L "$p" "$r$p"; \
    done; \
    mkdir -p $r/lib64 && cp -L /lib64/ld-linux-x86-64.so.2 $r/lib64/; \
    if [ -f /etc/ssl/certs/ca-certificates.crt ]; then cp /etc/ssl/certs/ca-certificates.crt $r/etc/ssl/certs/; fi; \
    printf 'root:x:0:0:root:/root:/nonexistent\nvla:x:10001:10001:vla-serve:/home/vla:/nonexistent\n' >$r/etc/passwd; \
    printf 'root:x:0:\nvla:x:10001:\n' >$r/etc/group; \
    chown -R 10001:10001 $r/home/vla $r/models; chmod 1777 $r/tmp

# 3. The runtime: no shell, no package manager; everything but the binaries.
FROM scratch AS runtime-base
COPY --from=rootfs /rootfs/ /
COPY --from=blas /opt/blas /opt/blas
COPY configs /etc/vla-serve/configs
ENV PATH=/usr/local/bin \
    VLA_SERVE_CONFIG=/etc/vla-serve/configs/docker.toml \
    HF_HOME=/models/hf \
    XDG_CACHE_HOME=/home/vla/.cache \
    RUST_LOG=info \
    NO_COLOR=1
USER 10001:10001
WORKDIR /home/vla
VOLUME ["/models"]
EXPOSE 8000 50051
# Healthy once every model has loaded (/readyz answers 503 while loading).
HEALTHCHECK --interval=5s --timeout=3s --start-period=300s --retries=3 \
  CMD ["/usr/local/bin/vla-healthcheck", "8000", "/readyz"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/vla-serve", "serve"]

# BLAS=mkl names the library; BLAS=none leaves VLA_SERVE_BLAS unset (an empty value is refused).
FROM runtime-base AS runtime-mkl
ENV VLA_SERVE_BLAS=/opt/blas/libmkl_rt.so.3 \
    LD_LIBRARY_PATH=/opt/blas
FROM runtime-base AS runtime-none
FROM runtime-${BLAS} AS runtime

# 4. The binaries a host build made (docker/image.sh puts them in prebuilt/ of its context).
FROM runtime AS prebuilt
COPY prebuilt/vla-serve prebuilt/vla-healthcheck /usr/local/bin/

# 5. The default path: compile both in the image.
FROM ${RUST_IMAGE} AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p vla-serve \
 && install -D target/release/vla-serve /out/vla-serve \
 && cc -O2 -static -s -o /out/vla-healthcheck docker/healthcheck.c

FROM runtime
COPY --from=build /out/vla-serve /out/vla-healthcheck /usr/local/bin/
