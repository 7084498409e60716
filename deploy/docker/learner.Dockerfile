# syntax=docker/dockerfile:1
# The learner image: the learner-only `iqrl` (built without the embedded Python) with the
# libtorch and CUDA libraries of the torch 2.11.0 CUDA wheel from PyPI (the node needs
# only the NVIDIA driver and container toolkit). No Python in the image: the learner
# reads task sizes from its table and never starts dm_control.
# The build stage installs through scripts/setup, exactly as the README installs; the
# runtime stage copies the binary and the wheel's shared libraries to the places the
# binary's rpath names (.venv/lib/python3.11/site-packages/{torch/lib,nvidia}).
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
# .venv with torch 2.11.0 (CUDA), then the learner-only binary, which links libtorch
# from that .venv (target/learner-only/iqrl).
RUN scripts/setup && scripts/build-learner-binary

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --uid 1000 --user-group --create-home iqrl \
 && mkdir -p /runs && chown iqrl:iqrl /runs
WORKDIR /opt/iqrl
COPY --from=build /opt/iqrl/.venv/lib/python3.11/site-packages/torch/lib .venv/lib/python3.11/site-packages/torch/lib
COPY --from=build /opt/iqrl/.venv/lib/python3.11/site-packages/nvidia .venv/lib/python3.11/site-packages/nvidia
COPY --from=build /opt/iqrl/target/learner-only/iqrl target/learner-only/iqrl
COPY deploy/bin deploy/bin
ENV IQRL_BIN=/opt/iqrl/target/learner-only/iqrl \
    PATH=/opt/iqrl/target/learner-only:$PATH \
    IQRL_LISTEN=0.0.0.0:50051
USER iqrl
EXPOSE 50051
ENTRYPOINT ["/opt/iqrl/deploy/bin/learner-start"]
