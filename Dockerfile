# The ARMM daemon on its embedded simulated hardware (or real hardware with another config).
#   docker build -t armm . && docker run -p 8000:8000 -v armm-state:/root/.local/state/armm armm
#   docker run -p 8000:8000 -v $PWD/config.hardware.yaml:/app/config.yaml armm
# the console's browser libraries, from the npm registry as web/package-lock.json pins them
FROM node:20-slim AS console
WORKDIR /web
COPY web/package.json web/package-lock.json web/.npmrc ./
RUN npm ci

# the wheel, with the compiled control cycle (a C++ compiler here only; CMake and the C++ libraries
# it links against come from the package index, DAQP's sources through pip)
FROM python:3.11-slim AS wheel
RUN apt-get update && apt-get install -y --no-install-recommends g++ gcc && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md CMakeLists.txt ./
COPY cpp ./cpp
COPY armm_server ./armm_server
COPY drivers ./drivers
COPY experiments ./experiments
COPY planner ./planner
COPY simulators ./simulators
COPY web ./web
COPY --from=console /web/node_modules ./web/node_modules
RUN pip wheel --no-cache-dir --no-deps -w /wheels .

FROM python:3.11-slim
WORKDIR /app
COPY --from=wheel /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
COPY config.yaml config.schema.json ./
# tokens, the first-start token (its dashboard URL is in `docker logs`) and the audit log
VOLUME /root/.local/state/armm
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=2).status != 200)"
CMD ["armm-server", "--host", "0.0.0.0", "--port", "8000", "--config", "/app/config.yaml"]
