# One image for every facefind service (learner, actor, evaluator, recorder, bridge, camera emulator).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
# The CPU build of torch keeps the image small (the default index pulls CUDA wheels).
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.2,<2.15"
COPY pyproject.toml README.md ./
COPY facefind_common ./facefind_common
COPY services ./services
RUN pip install .
VOLUME ["/data", "/runs"]
ENTRYPOINT []
CMD ["facefind", "--help"]
