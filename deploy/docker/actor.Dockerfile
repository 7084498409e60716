# syntax=docker/dockerfile:1
# The actor image: `iqrl` for CPU nodes, with the CPU build of torch 2.11.0 (a few
# hundred MB instead of the CUDA wheel's GBs) and dm_control rendering through OSMesa.
# Installed by scripts/setup, exactly as the README installs it; pip's extra index is
# the only difference, and it changes which wheel of the same pinned torch is chosen.
# Build from the repository root:
#   docker build -f deploy/docker/actor.Dockerfile -t iqrl-actor .
# Run:
#   docker run -e IQRL_LEARNER=http://learner-host:50051 -e IQRL_ENVS=4 iqrl-actor

FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3.11 python3.11-venv libpython3.11-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/iqrl
COPY . .
ENV PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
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
RUN scripts/setup \
 && useradd --uid 1000 --user-group --create-home iqrl
ENV IQRL_BIN=/opt/iqrl/target/release/iqrl \
    PATH=/opt/iqrl/target/release:$PATH \
    MUJOCO_GL=osmesa
USER iqrl
ENTRYPOINT ["/opt/iqrl/deploy/bin/actor-start"]
