# syntax=docker/dockerfile:1
# One image for the API and every worker pool (docker-compose.yml: api, worker-cpu, worker-gpu).
# Build: docker compose build   (or: docker build -t wanda .)
FROM python:3.11.14-slim-bookworm

# System libraries the wheels load at import/run time:
#   libgl1, libglib2.0-0   opencv-python-headless
#   libegl1, libegl-mesa0, libgl1-mesa-dri   pybullet's EGL renderer (Mesa llvmpipe on CPU hosts;
#                          on GPU hosts nvidia-container-toolkit mounts NVIDIA's EGL vendor library)
#   libgomp1               OpenMP runtime (pinocchio/coal, numpy/scipy kernels)
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
        libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# Writable places for the non-root user: scratch (compose mounts a volume there) and
# WANDA_HOME, where embedded mode (`wanda run`, `wanda serve` without a broker) keeps its state.
ENV WANDA_HOME=/var/lib/wanda
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin wanda \
 && mkdir -p /var/cache/wanda /var/lib/wanda \
 && chown wanda:wanda /var/cache/wanda /var/lib/wanda

WORKDIR /app

# Dependencies first, from pyproject.toml alone (all pinned there), so editing the source does not
# reinstall them: this layer is rebuilt only when pyproject.toml changes.
COPY pyproject.toml ./
RUN --mount=type=cache,target=/root/.cache/pip \
    python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# torch is not a dependency yet. When a stage needs it, build with --build-arg INSTALL_TORCH=1:
# the default index is PyTorch's CPU wheels (plain `pip install torch` would pull a multi-GB CUDA
# build). CUDA variant for worker-gpu (same Dockerfile, a second image tag), e.g.
#   docker build --build-arg INSTALL_TORCH=1 \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cuNNN -t wanda-gpu .
# with cuNNN the CUDA build of torch 2.13.0 that the GPU hosts' driver supports. The CUDA wheels
# bundle their own CUDA runtime, so the base image stays the same.
ARG INSTALL_TORCH=0
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN --mount=type=cache,target=/root/.cache/pip \
    if [ "$INSTALL_TORCH" = "1" ]; then \
        pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"; \
    fi

# The project itself (its dependencies are already in place). alembic.ini and migrations/ stay in
# /app, the working directory, for `alembic upgrade head`.
COPY . .
RUN pip install --no-deps . \
 && rm -rf build ./*.egg-info

USER wanda
EXPOSE 8000
CMD ["wanda", "serve", "--host", "0.0.0.0", "--port", "8000"]
