# syntax=docker/dockerfile:1
# The pvit6d pose service: REST on 8000, gRPC on 50051, the bundled default model inside.
#
#   docker build -t pvit6d:cpu .                              CPU image (default)
#   docker build -t pvit6d:cuda --build-arg VARIANT=cuda .    CUDA image (PyPI's CUDA torch + torchvision)
#   docker run --rm -p 8000:8000 -p 50051:50051 --stop-timeout 45 pvit6d:cpu
#   docker run --rm --gpus all -p 8000:8000 -p 50051:50051 --stop-timeout 45 pvit6d:cuda
#
# Both variants use the same Python base: torch's CUDA wheels carry the CUDA user-space libraries as
# pinned pip packages (deploy/requirements-cuda.lock), and the NVIDIA Container Toolkit mounts the
# host driver, so a CUDA base image would only add a second copy of those libraries.
# Every install step is deploy/install.sh, which tests/deploy/ runs in a fresh venv. See deploy/README.md.

ARG PYTHON_IMAGE=python:3.11.7-slim-bookworm
ARG VARIANT=cpu

# ---- builder: the venv with the pinned dependencies, then the project ----------------------------
FROM ${PYTHON_IMAGE} AS builder
ARG VARIANT
ARG TORCH_INDEX=auto
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
# Dependencies first: this layer is rebuilt only when a lock file or the script changes.
COPY deploy/install.sh deploy/requirements.lock deploy/requirements-cuda.lock deploy/
RUN sh deploy/install.sh --stage deps --variant "${VARIANT}" --torch-index "${TORCH_INDEX}" /opt/venv
# The project (with the bundled model pvit6d/weights/default/, shipped as package data).
COPY pyproject.toml README.md ./
COPY protos/ protos/
COPY service/ service/
COPY pvit6d/ pvit6d/
RUN sh deploy/install.sh --stage app --require-bundled-model /opt/venv

# ---- runtime: the venv and nothing else of the build ----------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime-cpu

FROM ${PYTHON_IMAGE} AS runtime-cuda
# Read by the NVIDIA Container Toolkit: which GPUs and driver parts to expose.
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility

# hadolint ignore=DL3006
FROM runtime-${VARIANT} AS runtime
ARG VARIANT
LABEL org.opencontainers.image.title="pvit6d" \
      org.opencontainers.image.description="6D object-pose estimation service (PViT-6D), REST and gRPC" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.pvit6d.variant="${VARIANT}"
RUN groupadd --system --gid 10001 pvit6d \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /tmp --shell /usr/sbin/nologin pvit6d
COPY --from=builder /opt/venv /opt/venv
COPY deploy/healthcheck.py /opt/pvit6d/healthcheck.py
# HOME and TMPDIR are /tmp: with a read-only root filesystem it is the one writable place (mount an
# emptyDir / tmpfs there); the gRPC contract is compiled into $TMPDIR at start.
ENV PATH=/opt/venv/bin:${PATH} \
    HOME=/tmp \
    TMPDIR=/tmp \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PVIT6D_HOST=0.0.0.0 \
    PVIT6D_HTTP_PORT=8000 \
    PVIT6D_GRPC_PORT=50051
WORKDIR /tmp
USER 10001:10001
EXPOSE 8000 50051
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
    CMD ["/opt/venv/bin/python", "/opt/pvit6d/healthcheck.py", "/healthz/live"]
# The service handles SIGTERM itself: readiness false, stop accepting, answer what was accepted, exit 0
# within PVIT6D_DRAIN_TIMEOUT_S (30 s). Exec form, so Python gets the signal (no shell in between).
STOPSIGNAL SIGTERM
ENTRYPOINT ["/opt/venv/bin/python", "-m", "service"]
