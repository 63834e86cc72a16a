# modec services image: one image, the command picks the service (modec budget|learner|actor|router|up).
#
# With a registry:    docker build -t modec:latest .            (BASE defaults to python:3.11-slim)
#   torch must be the CPU build: pass your mirror's CPU wheel index,
#   docker build --build-arg PIP_EXTRA_INDEX_URL=<cpu-wheel-index> .
#   (from plain PyPI torch==2.13.0 resolves to a multi-GB CUDA build).
# Without a registry: deploy/docker/prepare builds the base from Debian packages and a wheelhouse on
#   the host, then this file with --build-arg BASE=modec-base:bookworm; whatever lies in
#   deploy/docker/wheelhouse (with its requirements.txt) is installed with --no-index from there.
#
# Layers: the dependencies (a venv of about 2 GB) depend only on pyproject.toml and the wheelhouse;
# the project's code is installed on top of them in the last layers, so a change of the code
# rebuilds and re-copies only those.
ARG BASE=python:3.11-slim

FROM ${BASE} AS deps
ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/modec
COPY deploy/docker/wheelhouse /wheelhouse
COPY pyproject.toml /tmp/pyproject.toml
# the project's dependencies and build backend, read from pyproject.toml (the code is not here yet)
RUN python3 -c "import tomllib; p = tomllib.load(open('/tmp/pyproject.toml', 'rb')); \
print('\n'.join(p['project']['dependencies'] + p['build-system']['requires']))" > /tmp/wanted.txt \
    && if [ -f /wheelhouse/requirements.txt ]; then \
        /opt/modec/bin/pip install -q --no-index --find-links /wheelhouse -r /wheelhouse/requirements.txt -r /tmp/wanted.txt; \
    else \
        /opt/modec/bin/pip install -q -r /tmp/wanted.txt; \
    fi

FROM ${BASE}
COPY --from=deps /opt/modec /opt/modec
ENV PATH=/opt/modec/bin:${PATH} \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    XDG_CONFIG_HOME=/tmp/xdg \
    MPLCONFIGDIR=/tmp/matplotlib
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
# the project itself, without its dependencies (they are above) and without a build environment
RUN pip install -q --no-index --no-deps --no-build-isolation . \
    && rm -rf build ./*.egg-info \
    && pip check \
    && rerun analytics disable >/dev/null \
    && modec --help >/dev/null

VOLUME ["/runs"]

ENTRYPOINT []
CMD ["modec", "--help"]
