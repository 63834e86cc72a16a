# modec services image: one image, the command picks the service (modec budget|learner|actor|up).
# torch must be the CPU build: pass the CPU wheel index of your mirror, e.g.
#   docker build --build-arg PIP_EXTRA_INDEX_URL=<cpu-wheel-index> .
# (from plain PyPI torch==2.13.0 resolves to a multi-GB CUDA build).
FROM python:3.11-slim

ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 \
    XDG_CONFIG_HOME=/tmp/xdg

WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install . && rerun analytics disable

VOLUME ["/runs"]
ENTRYPOINT []
CMD ["modec", "--help"]
