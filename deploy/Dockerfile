# syntax=docker/dockerfile:1
#
# corridor: one image for the API server (`corridor serve`, the CMD) and for the Ray nodes
# (KubeRay head/worker pods, RayJob submitters, cluster-launcher containers: ray[default] is a
# dependency, and KubeRay replaces the CMD with its own `ray start`).
#
# The build context is the repository root; the ignore rules are in deploy/Dockerfile.dockerignore
# (BuildKit reads <Dockerfile>.dockerignore next to the Dockerfile).
#
#   CPU (default):
#     docker build -f deploy/Dockerfile -t corridor:cpu .
#   CUDA torch wheels on the same base (same Python as the CPU image; torch's CUDA wheels bring
#   the CUDA runtime libraries, the node only needs the NVIDIA driver + container toolkit):
#     docker build -f deploy/Dockerfile -t corridor:cuda \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#   A CUDA base image (its python3 is used: Ubuntu 24.04 has 3.12):
#     docker build -f deploy/Dockerfile -t corridor:cuda \
#       --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#
# Every download happens here, at build time; the running container downloads nothing.

ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# torch comes from the PyTorch index (CPU wheels by default), pinned like constraints-cpu.txt.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Ray, pinned like constraints-cpu.txt and the KubeRay manifests' rayVersion: every node of a
# cluster and the Ray client in the API pod must run the same Ray.
ARG RAY_VERSION=2.61.0
# Extra pip packages baked in, e.g. "boto3" for a cluster-launcher head on AWS (its autoscaler
# launches instances with boto3) -- so nothing is pip-installed when a node starts.
ARG EXTRA_PACKAGES=""

ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1

# libgl1 + libglib2.0-0: opencv-python; wget: KubeRay's exec probes; bash: KubeRay starts Ray
# with `bash -lc`. python3 + venv only where the base image has no python3 (CUDA bases).
RUN set -eux; \
    pkgs="ca-certificates bash wget libgl1 libglib2.0-0"; \
    command -v python3 >/dev/null 2>&1 || pkgs="$pkgs python3 python3-venv"; \
    apt-get update; \
    apt-get install -y --no-install-recommends $pkgs; \
    rm -rf /var/lib/apt/lists/*

RUN python3 -m venv /opt/venv
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
# Login shells (KubeRay's `bash -lc`) reset PATH in /etc/profile; profile.d puts the venv back.
RUN echo 'export PATH=/opt/venv/bin:$PATH' > /etc/profile.d/corridor-venv.sh

RUN pip install --upgrade pip "setuptools>=68" wheel \
 && pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

WORKDIR /opt/corridor

# Dependencies first, against empty packages (every package of pyproject.toml's
# [tool.setuptools.packages.find] include), so this layer is rebuilt only when pyproject.toml
# changes. The constraints keep the torch installed above (2.13.0+cpu satisfies ==2.13.0) and pin Ray.
COPY pyproject.toml README.md ./
RUN set -eux; \
    for p in datasets hardware workers training services experiments; do mkdir -p "$p" && touch "$p/__init__.py"; done; \
    echo "torch==${TORCH_VERSION}" > /tmp/pins.txt; \
    echo "ray==${RAY_VERSION}" >> /tmp/pins.txt; \
    pip install -c /tmp/pins.txt . ${EXTRA_PACKAGES}; \
    pip uninstall -y corridor; \
    rm -rf datasets hardware workers training services experiments build *.egg-info

# The project itself (a regular, non-editable install into /opt/venv).
COPY datasets ./datasets
COPY hardware ./hardware
COPY workers ./workers
COPY training ./training
COPY services ./services
COPY experiments ./experiments
RUN pip install --no-deps --no-build-isolation . \
 && rm -rf build *.egg-info /tmp/pins.txt \
 && corridor --help >/dev/null

# The committed APPO expert, needed at run time (`corridor rollout --policy deadly-corridor-appo`).
# A non-editable install cannot find it next to the package, so the registry path is set below.
COPY models/policies ./models/policies

# The runtime user: uid/gid 10001, numeric in USER because Kubernetes' runAsNonRoot can only
# verify a numeric user (deploy/k8s/*.yaml run as 10001 too).
RUN set -eux; \
    groupadd --gid 10001 corridor; \
    useradd --uid 10001 --gid 10001 --home-dir /home/corridor --create-home --shell /bin/bash corridor; \
    mkdir -p /data; \
    chown 10001:10001 /data

# CORRIDOR_HOST=0.0.0.0: a container must listen beyond its own loopback (the server's default
# stays 127.0.0.1). HOME is explicit: the Ray cluster launcher reads it from the image config.
ENV HOME=/home/corridor \
    CORRIDOR_HOST=0.0.0.0 \
    CORRIDOR_PORT=8000 \
    CORRIDOR_HOME=/data \
    CORRIDOR_POLICY_REGISTRY=/opt/corridor/models/policies

# ViZDoom writes _vizdoom.ini into the working directory: it must be writable.
WORKDIR /home/corridor
USER 10001:10001

EXPOSE 8000
CMD ["corridor", "serve"]
