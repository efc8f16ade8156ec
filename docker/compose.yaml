# docker compose -f docker/compose.yaml up --build
# One GeoGS server on the first NVIDIA GPU (remove the `deploy` block to run on lavapipe).
# The demo against it: docker compose -f docker/compose.yaml run --rm geogs demo /usr/share/geogs/sample
services:
  geogs:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: geogs:latest
    command: ["serve", "--grpc", "0.0.0.0:50051", "--http", "0.0.0.0:8080", "--data-dir", "/data/sessions", "--drain-timeout-s", "10", "--max-sessions", "4"]
    environment:
      # Required once the ports are reachable by others: `export GEOGS_API_KEY=$(openssl rand -hex 32)`.
      GEOGS_API_KEY: ${GEOGS_API_KEY:-}
      RUST_LOG: warn,geogs=info
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    volumes:
      - geogs-data:/data
    # Drain (10 s) plus finishing every open session's final adjustment.
    stop_grace_period: 120s
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu, graphics, compute, utility]
volumes:
  geogs-data:
