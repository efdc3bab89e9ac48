# syntax=docker/dockerfile:1
# CPU image of vla-serve.
#   docker build -f docker/Dockerfile -t vla-serve .
#   docker run --rm -p 8000:8000 -p 50051:50051 vla-serve                      # demo policy
#   docker run --rm -p 8000:8000 -p 50051:50051 -v /data/models:/models:ro \
#     -v $PWD/my.toml:/config/vla-serve.toml:ro -e VLA_SERVE_CONFIG=/config/vla-serve.toml vla-serve
# Contract: checkpoints under /models (read-only is fine; `hf://` downloads go to /models/hf
# when writable), config via VLA_SERVE_CONFIG or `--config`, REST :8000, gRPC :50051,
# runs as uid 10001, SIGTERM drains in-flight requests and exits 0.
# BLAS: by default the image carries Intel MKL (from PyPI, ~450 MB of libraries) and serves every
# CPU Linear and attention through it (VLA_SERVE_BLAS; BENCHMARKS.md: 1.9x -> 1.2x PyTorch's
# time in f32). `--build-arg BLAS=none` builds a slim image on candle's own GEMM (the server then
# logs that VLA_SERVE_BLAS could not be loaded and carries on). On AMD EPYC (Zen 3) the default
# path (candle's GEMM, f32 weights in our AVX2 panels) beats MKL in f32 (BENCHMARKS.md, sessions
# 5-7): `-e VLA_SERVE_BLAS=` (empty) keeps the MKL image on it (bf16 there was measured through
# MKL only: 0.10x PyTorch).

FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p vla-serve \
 && install -D target/release/vla-serve /out/vla-serve

FROM python:3.11-slim-bookworm AS blas
ARG BLAS=mkl
RUN mkdir -p /opt/blas \
 && if [ "$BLAS" = "mkl" ]; then \
      pip download --quiet --no-deps -d /tmp/w mkl==2026.2.2 \
      && python -m zipfile -e /tmp/w/mkl-*.whl /tmp/x \
      && cd /tmp/x/mkl-*.data/data/lib \
      && cp libmkl_rt.so.3 libmkl_core.so.3 libmkl_gnu_thread.so.3 libmkl_intel_lp64.so.3 \
            libmkl_def.so.3 libmkl_mc3.so.3 libmkl_avx2.so.3 libmkl_avx512.so.3 libmkl_avx10.so.3 /opt/blas/ \
      && rm -rf /tmp/w /tmp/x; \
    fi

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --create-home --home-dir /home/vla vla \
 && mkdir -p /models /config \
 && chown vla:vla /models
COPY --from=build /out/vla-serve /usr/local/bin/vla-serve
COPY --from=blas /opt/blas /opt/blas
COPY configs /etc/vla-serve/configs
ENV VLA_SERVE_CONFIG=/etc/vla-serve/configs/docker.toml \
    VLA_SERVE_BLAS=/opt/blas/libmkl_rt.so.3 \
    LD_LIBRARY_PATH=/opt/blas \
    HF_HOME=/models/hf \
    XDG_CACHE_HOME=/home/vla/.cache \
    RUST_LOG=info
USER vla
WORKDIR /home/vla
VOLUME ["/models"]
EXPOSE 8000 50051
# Healthy once every model has loaded (503 while loading).
HEALTHCHECK --interval=10s --timeout=3s --start-period=300s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8000/readyz >/dev/null || exit 1
STOPSIGNAL SIGTERM
ENTRYPOINT ["vla-serve", "serve"]
