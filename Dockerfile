# Image of the API and the worker (Neo4j runs in its own official container, see docker-compose.yml).
# The operator console's script bundle (three.js + the console's code) is built with npm in a first stage.
FROM node:20-slim AS console
WORKDIR /console
COPY service/api/console/package.json service/api/console/package-lock.json service/api/console/build.mjs ./
COPY service/api/console/src ./src
RUN npm ci --no-audit --no-fund && node build.mjs

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 libgomp1 libusb-1.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY cypher ./cypher
COPY --from=console /console/static/build ./service/api/console/static/build
# EXTRAS: "api" (the query service: no open3d or pybullet) or "worker" (perception too; compose builds one image
# of each). PyTorch comes from its CPU wheel index first, so that no CUDA library is installed.
ARG EXTRAS=worker
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN if [ "$EXTRAS" = worker ]; then torch="torch torchvision==0.29.2"; else torch=torch; fi \
    && pip install --index-url "$TORCH_INDEX" $torch \
    && pip install ".[$EXTRAS]"
RUN useradd --create-home ssg && mkdir -p /spool && chown ssg /spool
USER ssg
EXPOSE 8000
CMD ["ssg", "api", "--host", "0.0.0.0"]
