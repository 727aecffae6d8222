# One nsres image for every service: `docker run nsres router|archive|master|worker ...`.
#
# Build context needs the CPU torch wheel. The project pins torch==2.13.0; on Linux x86_64
# PyPI's wheel of that version is the CUDA build, so take the CPU build from PyTorch's index:
#   pip download torch==2.13.0 --no-deps -d deploy/build/wheels \
#       --index-url https://download.pytorch.org/whl/cpu
#   docker build -t nsres:latest .
# (deploy/compose-test.sh does both.)  Ordered for the layer cache: torch and the pinned
# dependencies are one venv layer, rebuilt only when the wheel or the dependency list
# changes; a source change only rebuilds the small project wheel and its install layer.

ARG PYTHON_IMAGE=python:3.11-slim

# --- the dependency list alone, so editing other parts of pyproject.toml keeps the cache
FROM ${PYTHON_IMAGE} AS requirements
COPY pyproject.toml /src/
RUN python -c "import tomllib; \
deps = tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']; \
print('\n'.join(deps))" > /requirements.txt

# --- deps: a venv in /opt/nsres with CPU torch (local wheel) and the pinned dependencies
FROM ${PYTHON_IMAGE} AS deps
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN python -m venv /opt/nsres
COPY deploy/build/wheels/ /wheels/
RUN /opt/nsres/bin/pip install -q /wheels/torch-2.13.0*.whl
COPY --from=requirements /requirements.txt /requirements.txt
# torch==2.13.0 in the list is already satisfied by the local 2.13.0+cpu wheel.
RUN /opt/nsres/bin/pip install -q -r /requirements.txt
# torch's C++ headers, cmake files and C++ test binaries (~180 MB) are never used at run time
# (torch_shm_manager is: it serves torch.multiprocessing's file_system sharing).
RUN cd /opt/nsres/lib/python3.11/site-packages/torch \
 && rm -rf include share test \
 && find bin -type f ! -name torch_shm_manager -delete

# --- wheel: the project itself, built with setuptools that never reaches the runtime image
FROM ${PYTHON_IMAGE} AS wheel
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN python -m venv /opt/buildtools && /opt/buildtools/bin/pip install -q "setuptools>=68" wheel
COPY pyproject.toml setup.py README.m[d] /src/
COPY nsres/ /src/nsres/
COPY common/ /src/common/
COPY services/ /src/services/
COPY configs/ /src/configs/
RUN /opt/buildtools/bin/pip wheel -q --no-deps --no-build-isolation -w /dist /src

# --- runtime: the venv, the project (non-editable), a non-root user; no build tools, no caches
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="nsres" \
      org.opencontainers.image.description="Distributed NSR-ES for Atari over Eclipse Zenoh"
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/nsres nsres \
 && mkdir -p /app/runs /data /noise \
 && chown nsres:nsres /app /app/runs /data /noise
COPY --from=deps /opt/nsres /opt/nsres
COPY --from=wheel /dist/ /tmp/dist/
# The project is byte-compiled at install (the nsres user cannot write __pycache__ under
# /opt/nsres); PYTHONDONTWRITEBYTECODE only keeps pip's own bytecode out of the layer.
RUN PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore \
    PYTHONDONTWRITEBYTECODE=1 \
    /opt/nsres/bin/pip install -q --no-deps /tmp/dist/nsres-*.whl \
 && /opt/nsres/bin/pip check \
 && rm -rf /tmp/dist
ENV PATH=/opt/nsres/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /app
USER nsres
# 7447: zenoh (only the router listens).  /app/runs holds the master's run folders, /data
# the archive's, /noise the noise table file the host's workers and master share
# (NSRES_NOISE_CACHE); named volumes mounted there start out owned by nsres.
EXPOSE 7447/tcp
VOLUME ["/app/runs", "/data", "/noise"]
ENTRYPOINT ["nsres"]
CMD ["--help"]
