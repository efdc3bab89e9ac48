# The robot beside the policy server: clients/python as a fixed-rate control loop over gRPC
# `Session` (docker/robot/robot.py), logging every action it executes with its timestep.
#   docker/image.sh robot                       # -> vla-robot:local, on docker/base.sh's base
#   docker run --rm --network NET vla-robot:local --server vla-server:50051 --hz 10 --steps 100
# The context is the one docker/image.sh assembles: pylib/ (grpcio, grpcio-tools, protobuf for
# Python 3.11), proto/, clients/python/, robot.py.
ARG BASE=debian:bookworm-slim
FROM ${BASE}
RUN command -v python3 >/dev/null \
 || { apt-get update && apt-get install -y --no-install-recommends python3 && rm -rf /var/lib/apt/lists/*; }
COPY pylib /opt/pylib
COPY proto /app/proto
COPY clients/python /app/clients/python
COPY robot.py /app/robot.py
ENV PYTHONPATH=/opt/pylib:/app/clients/python \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
USER 10002:10002
WORKDIR /tmp
ENTRYPOINT ["python3", "/app/robot.py"]
