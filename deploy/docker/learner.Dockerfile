# syntax=docker/dockerfile:1
# The learner image: `iqrl` with the CUDA build of torch 2.11.0 (the PyPI wheel, which
# brings its own CUDA libraries; the node needs only the NVIDIA driver and container
# toolkit). Installed by scripts/setup, exactly as the README installs it.
# Build from the repository root:
#   docker build -f deploy/docker/learner.Dockerfile -t iqrl-learner .
# Run (Kubernetes: deploy/k8s; by hand):
#   docker run --gpus 1 -v $PWD/runs:/runs -e IQRL_TASK=walker-walk \
#     -e IQRL_RUN_DIR=/runs/walker-walk-s1 -p 50051:50051 iqrl-learner

FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3.11 python3.11-venv libpython3.11-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/iqrl
COPY . .
# .venv with torch 2.11.0 (CUDA), dm-control and mujoco; then the release binary,
# which links libtorch from that .venv.
RUN scripts/setup && cargo build --release --locked --bin iqrl

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3.11 python3.11-venv libpython3.11-dev ca-certificates \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/iqrl
COPY --from=build /opt/iqrl/.venv .venv
COPY --from=build /opt/iqrl/target/release/iqrl target/release/iqrl
COPY scripts scripts
COPY deploy/bin deploy/bin
COPY requirements.txt requirements-test.txt ./
# Same script again: the Python packages are in place (its stamps match), so this only
# installs the Debian packages it lists and links libpython where the binary looks.
RUN scripts/setup \
 && useradd --uid 1000 --user-group --create-home iqrl \
 && mkdir -p /runs && chown iqrl:iqrl /runs
ENV IQRL_BIN=/opt/iqrl/target/release/iqrl \
    PATH=/opt/iqrl/target/release:$PATH \
    IQRL_LISTEN=0.0.0.0:50051
USER iqrl
EXPOSE 50051
ENTRYPOINT ["/opt/iqrl/deploy/bin/learner-start"]
