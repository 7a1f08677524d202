# syntax=docker/dockerfile:1
# mcalflow: metacalibration shear measurement on Dask, as one image for the driver
# (`mcalflow run`), the Dask scheduler (`dask scheduler`) and the workers (`dask worker`).
#
#   docker build -f deploy/docker/Dockerfile -t mcalflow:0.1.0 .        # from the repository root
#   docker run --rm mcalflow:0.1.0 demo
#   docker run --rm -v "$PWD/data:/data" mcalflow:0.1.0 run /data/meds/*.fits --out /data/run1
#
# Base image: an exact Python release on an exact Debian release. For a reproducible
# build pin the digest as well (docker buildx imagetools inspect python:3.11.11-slim-bookworm):
#   --build-arg PYTHON_IMAGE=python:3.11.11-slim-bookworm@sha256:<digest>
ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

# --- build: a virtual environment with mcalflow and its dependencies ---------------------
FROM ${PYTHON_IMAGE} AS build
# a compiler for any dependency without a wheel for this platform; not in the final image
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/mcalflow
WORKDIR /src
COPY pyproject.toml README.md ./
COPY src/ src/
# extras to include, e.g. --build-arg MCALFLOW_EXTRAS=hpc for dask-jobqueue (--cluster)
ARG MCALFLOW_EXTRAS=""
RUN /opt/mcalflow/bin/pip install --no-cache-dir ".${MCALFLOW_EXTRAS:+[${MCALFLOW_EXTRAS}]}"

# --- runtime ------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="mcalflow" \
      org.opencontainers.image.description="Weak-lensing metacalibration shear measurement on Dask" \
      org.opencontainers.image.licenses="BSD-3-Clause"

# numba caches compiled kernels per CPU name and features. "generic" (x86-64 without
# host-specific extensions) makes the cache warmed below load on every node, whatever
# CPU built the image; build with --build-arg NUMBA_CPU_NAME=<LLVM CPU name of the nodes>
# (e.g. skylake-avx512) for a cluster of identical nodes: faster kernels, and a cache
# that only loads on such CPUs (elsewhere each process compiles again).
ARG NUMBA_CPU_NAME=generic
ENV PATH=/opt/mcalflow/bin:${PATH} \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/opt/mcalflow/numba-cache \
    NUMBA_CPU_NAME=${NUMBA_CPU_NAME} \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MPLBACKEND=Agg \
    HOME=/home/mcalflow

# a fixed numeric UID, so that Kubernetes' runAsNonRoot can check it; group 0 may write
# the cache too, for platforms that run images as an arbitrary UID in group 0 (OpenShift)
RUN groupadd --gid 10001 mcalflow \
    && useradd --uid 10001 --gid 10001 --create-home --home-dir /home/mcalflow \
       --shell /usr/sbin/nologin mcalflow \
    && mkdir -p /opt/mcalflow/numba-cache /data \
    && chown 10001:0 /opt/mcalflow/numba-cache /data \
    && chmod 2775 /opt/mcalflow/numba-cache /data
COPY --from=build /opt/mcalflow /opt/mcalflow
COPY deploy/docker/warm_numba.py /opt/mcalflow/share/warm_numba.py
COPY --chmod=755 deploy/docker/entrypoint.sh /usr/local/bin/mcalflow-entrypoint

USER 10001:10001
# compile every kernel once now, as this user, so no pod compiles at start-up; then a
# quick end-to-end check of the installation
RUN python /opt/mcalflow/share/warm_numba.py \
    && chmod -R g=u /opt/mcalflow/numba-cache \
    && mcalflow demo --n 8

WORKDIR /data
# `mcalflow ARGS` (other programs on the PATH, e.g. `dask scheduler`, run as given)
ENTRYPOINT ["mcalflow-entrypoint"]
CMD ["--help"]
