# Image of the API and the worker (Neo4j runs in its own official container, see docker-compose.yml).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 libgomp1 libusb-1.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY cypher ./cypher
RUN pip install .
RUN useradd --create-home ssg && mkdir -p /spool && chown ssg /spool
USER ssg
EXPOSE 8000
CMD ["ssg", "api", "--host", "0.0.0.0"]
