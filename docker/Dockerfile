# syntax=docker/dockerfile:1
# GeoGS server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t geogs .
# Runs `geogs serve` with gRPC on 50051 and REST on 8080, sessions under the /data volume.
# On a machine with an NVIDIA GPU and the NVIDIA Container Toolkit (`--gpus all`), wgpu uses the
# driver's Vulkan ICD, which the toolkit mounts for the "graphics" capability; without a GPU it
# falls back to Mesa lavapipe (CPU Vulkan, slow but correct). tests/integration/cli.rs keeps the ports,
# flags, env and paths of this file, compose.yaml and k8s/ consistent with the server.

FROM rust:1-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY shaders shaders
COPY src src
# The browser viewer's built bundle, embedded in the binary (no Node in the image).
COPY viewer/dist viewer/dist
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin geogs && cp target/release/geogs /usr/local/bin/geogs

FROM debian:bookworm-slim AS runtime
# libvulkan1: the Vulkan loader; mesa-vulkan-drivers: lavapipe when there is no GPU;
# python3-venv: for the onnxruntime wheel, whose libonnxruntime `ort` loads (load-dynamic).
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libvulkan1 mesa-vulkan-drivers python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/*
# The ONNX Runtime the monocular prior runs on, from PyPI (the version requirements-dev.txt pins).
RUN python3 -m venv /opt/onnxruntime \
 && /opt/onnxruntime/bin/pip install --no-cache-dir onnxruntime==1.22.0 \
 && ln -s "$(ls /opt/onnxruntime/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)" \
      /usr/local/lib/libonnxruntime.so
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=graphics,compute,utility \
    RUST_LOG=warn,geogs=info
COPY --from=build /usr/local/bin/geogs /usr/local/bin/geogs
COPY tests/fixtures/icl_livingroom1_60 /usr/share/geogs/sample
RUN useradd --system --uid 10001 --create-home --home-dir /home/geogs geogs \
 && mkdir -p /data && chown geogs /data
USER 10001
WORKDIR /data
VOLUME /data
EXPOSE 50051 8080
# SIGTERM drains: new sessions refused, open streams get --drain-timeout-s, every session is
# finished (final adjustment, outputs flushed) before the process exits.
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
  CMD ["python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=2)"]
ENTRYPOINT ["geogs"]
# Set GEOGS_API_KEY when the ports are reachable by others (the server warns when open).
CMD ["serve", "--grpc", "0.0.0.0:50051", "--http", "0.0.0.0:8080", "--data-dir", "/data/sessions", "--drain-timeout-s", "10"]
