# Production-style deployment for machines with a container engine:
#   NEO4J_PASSWORD=... docker compose up -d        (keys: ssg keys add --role write -> ./var/api_keys.json)
# Neo4j is the official 5.26 Community image; the API and the worker are built from the Dockerfile.
# No default password is accepted: compose refuses to start without NEO4J_PASSWORD, and the service refuses
# well-known passwords when SSG_ENV=production.
name: ssg

services:
  neo4j:
    image: neo4j:5.26-community
    environment:
      NEO4J_AUTH: "neo4j/${NEO4J_PASSWORD:?set NEO4J_PASSWORD}"
      NEO4J_server_memory_heap_max__size: "${NEO4J_HEAP:-2g}"
      NEO4J_server_memory_pagecache_size: "${NEO4J_PAGECACHE:-2g}"
      NEO4J_db_transaction_timeout: "60s"
      NEO4J_db_memory_transaction_max: "1g"
    ports:
      - "127.0.0.1:7687:7687"
      # Neo4j Browser (http://127.0.0.1:7474, user neo4j, NEO4J_PASSWORD), loopback only like Bolt.
      - "127.0.0.1:7474:7474"
    volumes:
      - neo4j-data:/data
    healthcheck:
      test: ["CMD-SHELL", "cypher-shell -u neo4j -p \"$${NEO4J_AUTH#neo4j/}\" 'RETURN 1' || exit 1"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 20s

  api:
    build:
      context: .
      args:
        EXTRAS: api
    command: ["ssg", "api", "--host", "0.0.0.0", "--port", "8000"]
    environment: &ssg-env
      SSG_ENV: production
      NEO4J_URI: bolt://neo4j:7687
      NEO4J_USER: neo4j
      NEO4J_PASSWORD: "${NEO4J_PASSWORD:?set NEO4J_PASSWORD}"
      # The one data directory (spool with its dead-letter folders); the keys file is mounted read-only beside it
      # under the name `ssg keys add` writes on the host ($SSG_HOME/api_keys.json, ./var by default).
      SSG_HOME: /var/lib/ssg
      SSG_API__API_KEYS_FILE: /run/ssg/api_keys.json
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - ssg-home:/var/lib/ssg
      - ${SSG_API_KEY_FILE:-./var/api_keys.json}:/run/ssg/api_keys.json:ro
    depends_on:
      neo4j:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"]
      interval: 10s
      timeout: 5s
      retries: 10

  worker:
    build:
      context: .
      args:
        EXTRAS: worker
    # Maps every map the API's ingest spool holds frames for, one writer lease per map (`ssg drain`):
    # `docker compose up --scale worker=N` runs N workers that share the maps, N maps side by side.
    command: ["ssg", "drain", "--follow"]
    environment: *ssg-env
    # A batch process beside the interactive API: when both want the cores, the worker's container weighs a
    # quarter of the API's (default 1024). Idle cores it still takes in full. `--nice` (SSG_WORKER__NICE)
    # does the same among the processes of one container or shell; across containers only the shares count.
    cpu_shares: 256
    volumes:
      - ssg-home:/var/lib/ssg
    depends_on:
      neo4j:
        condition: service_healthy

volumes:
  neo4j-data:
  ssg-home:
