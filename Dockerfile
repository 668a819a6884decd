# One image for every flextrack service (compose.yaml picks the command per service).
#   docker build -t flextrack:latest .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /app

# Dependencies first (a layer that survives code edits). Pass the CPU-only torch wheel index
# as TORCH_INDEX (--build-arg TORCH_INDEX=<url>) to keep CUDA out of the image.
ARG TORCH_INDEX=""
COPY pyproject.toml README.m[d] ./
RUN test -f README.md || touch README.md \
 && mkdir -p shared services \
 && touch shared/__init__.py services/__init__.py \
 && pip install ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} . \
 && pip uninstall -y flextrack

COPY shared ./shared
COPY services ./services
RUN pip install --no-deps . && mkdir -p /data/datasets /data/models /data/reports

# Unprivileged at run time; /data holds the datasets, models and reports volumes.
RUN useradd --create-home --uid 1000 flextrack && chown -R flextrack /data
USER flextrack

EXPOSE 7447
CMD ["python", "-m", "services.coordinator", "--help"]
