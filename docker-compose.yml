# StereoTwin on one host: the API and a worker sharing the named volume `stereotwin-data`
# (SQLite database + artefact files). See docs/service.md.
#
#   export STEREOTWIN_API_TOKEN=$(python -c "import secrets; print(secrets.token_urlsafe(32))")
#   docker compose up -d --build          # http://localhost:8000/docs
#   docker compose up -d --scale worker=3 # more workers
#
# For PostgreSQL set STEREOTWIN_DATABASE_URL for both services (artefacts stay on the volume).
name: stereotwin

x-stereotwin-env: &stereotwin-env
  STEREOTWIN_DATA_DIR: /data
  STEREOTWIN_ENVIRONMENT: ${STEREOTWIN_ENVIRONMENT:-production}
  STEREOTWIN_API_TOKEN: ${STEREOTWIN_API_TOKEN:?set STEREOTWIN_API_TOKEN (see docs/service.md)}
  STEREOTWIN_DATABASE_URL: ${STEREOTWIN_DATABASE_URL:-}
  STEREOTWIN_LEASE_SECONDS: ${STEREOTWIN_LEASE_SECONDS:-30}
  STEREOTWIN_HEARTBEAT_SECONDS: ${STEREOTWIN_HEARTBEAT_SECONDS:-5}
  STEREOTWIN_MAX_UPLOAD_BYTES: ${STEREOTWIN_MAX_UPLOAD_BYTES:-536870912}

services:
  api:
    build:
      context: .
      dockerfile: deploy/Dockerfile
    image: stereotwin:latest
    command: ["uvicorn", "app.main:app", "--http", "app.api.timeouts:HeaderTimeoutProtocol", "--host", "0.0.0.0", "--port", "8000", "--timeout-graceful-shutdown", "25"]
    environment: *stereotwin-env
    volumes:
      - stereotwin-data:/data
    ports:
      - "${STEREOTWIN_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 20s
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped

  worker:
    image: stereotwin:latest
    command: ["python", "-m", "worker"]
    environment: *stereotwin-env
    volumes:
      - stereotwin-data:/data
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "worker", "--check"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 20s
    # SIGTERM: the running job stops at its next step (a fit writes a checkpoint) and
    # goes back to the queue; the grace period covers the longest step.
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  stereotwin-data: {}
