# The workstation as two hosts, on CPU and with nothing pulled: the policy server and a robot
# container (docker/robot: clients/python as a 10 Hz control loop over gRPC Session) on an
# internal network of their own; the server's ports are published on the host's loopback only.
# The container test brings this project up (tests/container/main.rs, the compose scenario).
#   docker/image.sh server && docker/image.sh robot
#   docker-compose -f docker/compose.robot.yaml -p vla-robot up       # `docker compose` works too
#   docker-compose -f docker/compose.robot.yaml -p vla-robot down -v
# Env: VLA_REST_PORT (8000), VLA_GRPC_PORT (50051), ROBOT_STEPS (100), ROBOT_HZ (10).
version: "2.4"
services:
  vla-server:
    image: vla-serve:local
    read_only: true
    tmpfs:
      - /tmp:size=64m,mode=1777
    environment:
      XDG_CACHE_HOME: /tmp/cache
    cpus: 2
    mem_limit: 4g
    stop_grace_period: 20s
    ports:
      - "127.0.0.1:${VLA_REST_PORT:-8000}:8000"
      - "127.0.0.1:${VLA_GRPC_PORT:-50051}:50051"
    networks:
      link:
        aliases: [vla-server]
      host-side: {}
  robot:
    image: vla-robot:local
    read_only: true
    tmpfs:
      - /tmp:size=64m,mode=1777
    # The robot waits (bounded) for a ready model itself, then runs its loop and exits.
    command: ["--server", "vla-server:50051", "--hz", "${ROBOT_HZ:-10}", "--steps", "${ROBOT_STEPS:-100}", "--deadline-ms", "500"]
    depends_on: [vla-server]
    networks: [link]
networks:
  # The robot link: no way out of it but to the server.
  link:
    internal: true
  # Only for the published ports; nothing is masqueraded out through it.
  host-side:
    driver_opts:
      com.docker.network.bridge.enable_ip_masquerade: "false"
