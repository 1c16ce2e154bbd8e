# lubtwin image: multi-stage, non-root. Build from the repository root:
#   docker build -f docker/Dockerfile -t lubtwin .
#   docker run --rm lubtwin simulate --config demo --out /tmp/out
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY twin ./twin
COPY services ./services
COPY schemas ./schemas
RUN python -m pip install --no-cache-dir --upgrade pip \
 && python -m pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
# libgomp: a thread-safe numba threading layer (omp) for parallel kernels.
RUN apt-get update && apt-get install -y --no-install-recommends libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 lubtwin
COPY --from=build /wheels /wheels
RUN python -m pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
WORKDIR /app
COPY configs ./configs
ENV LUBTWIN_CONFIG_DIR=/app/configs \
    NUMBA_CACHE_DIR=/home/lubtwin/.cache/numba \
    NUMBA_THREADING_LAYER=omp
USER lubtwin
ENTRYPOINT ["lubtwin"]
CMD ["simulate", "--config", "demo", "--out", "/home/lubtwin/out"]
