# A workstation beside the robot: host networking (the controller reaches 127.0.0.1:8000 and
# :50051 with no port mapping), one GPU reserved, checkpoints from a host folder.
#   VLA_MODELS=/data/models VLA_CONFIG=oft-libero-spatial.toml docker compose -f docker/compose.yaml up --build
services:
  vla-serve:
    image: vla-serve:cuda
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    network_mode: host
    restart: unless-stopped
    stop_grace_period: 30s
    environment:
      VLA_SERVE_CONFIG: /config/${VLA_CONFIG:-demo.toml}
      HF_HOME: /models/hf
    volumes:
      - ${VLA_MODELS:-./models}:/models
      - ../configs:/config:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
