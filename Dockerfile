# The safety-estimator service: CPU torch, non-root, the default checkpoint inside,
# transitions and written checkpoints in the /data volume, serving on 0.0.0.0:8000
# (SAFETY_ESTIMATOR_HOST and SAFETY_ESTIMATOR_PORT move them, as outside a container;
# the health check follows the port).
#
#   docker build -t safety-estimator .
#   docker run -p 8000:8000 -v se-data:/data -e SAFETY_ESTIMATOR_WRITE_TOKEN=... safety-estimator
FROM python:3.11-slim

# The two install commands below are exactly the README's install
# (`pip install torch==2.13.0 && pip install .`); pip takes its options from
# the environment. On x86_64, PyPI's torch 2.13.0 wheel is the CUDA build
# (several GB); the extra index serves the same version as a CPU-only build
# (2.13.0+cpu), which pip prefers because it sorts after 2.13.0. Building
# with `--build-arg PIP_EXTRA_INDEX_URL=` takes torch from wherever pip is
# configured instead (a mirror, a wheel cache). The extra index is for the
# torch step alone (torch's own dependencies may come from it too): the
# package's other requirements come from pip's configured index only.
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1

WORKDIR /src
# torch first, in its own layer: a code change does not download it again.
RUN pip install torch==2.13.0

# The package, with the default checkpoint (trainer/checkpoints/*.safetensors) as package data.
COPY pyproject.toml README.md ./
COPY trainer/ trainer/
COPY service/ service/
RUN PIP_EXTRA_INDEX_URL='' pip install .

# Container plumbing (not part of the install): an unprivileged user owning the data dir,
# which group 0 may write too: OpenShift runs an image as an arbitrary uid in group 0.
RUN groupadd --system --gid 10001 app \
    && useradd --system --uid 10001 --gid app --home-dir /data --no-create-home app \
    && install -d -o app -g 0 -m 0775 /data

ENV SAFETY_ESTIMATOR_DATA_DIR=/data SAFETY_ESTIMATOR_HOST=0.0.0.0 HOME=/data
VOLUME ["/data"]
WORKDIR /data
USER 10001:10001
EXPOSE 8000

HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-P", "-m", "service.healthcheck"]

# No --host here: a flag would override SAFETY_ESTIMATOR_HOST, which the ENV above sets.
CMD ["safety-estimator", "serve"]
