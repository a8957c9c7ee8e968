# One image for every facefind service (learner, actor, evaluator, recorder, bridge, camera emulator).
# BASE_IMAGE is the official python:3.11-slim; the real-engine test (tests/compose_real) builds FROM a labelled
# local stand-in instead (docker/standin-python.sh), because no image registry is reachable there.
ARG BASE_IMAGE=python:3.11-slim

# The runtime dependencies, read from pyproject.toml: their layer below is rebuilt only when this list changes,
# not on every edit of pyproject.toml or the code.
FROM ${BASE_IMAGE} AS requirements
COPY pyproject.toml /tmp/
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt

FROM ${BASE_IMAGE}
ARG BASE_IMAGE
LABEL org.opencontainers.image.title="facefind" \
      org.opencontainers.image.description="facefind services (learner, actors, evaluator, recorder, bridge)" \
      org.facefind.base-image="${BASE_IMAGE}"
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
# The CPU build of torch keeps the image small (the default index pulls CUDA wheels). Already satisfied
# (and the index not asked) when the base image has it, as the stand-in does.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.2,<2.15"
COPY --from=requirements /tmp/requirements.txt /tmp/requirements.txt
RUN pip install -r /tmp/requirements.txt
COPY pyproject.toml README.md ./
COPY facefind_common ./facefind_common
COPY services ./services
# setuptools is there (torch depends on it): no build isolation, nothing more to download.
RUN pip install --no-deps --no-build-isolation .
VOLUME ["/data", "/runs"]
ENTRYPOINT []
CMD ["facefind", "--help"]
