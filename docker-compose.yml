# facefit: Redis, the API and (scalable) workers.
#   make model                                   # builds ./models/default.npz on the host
#   docker compose up --build --scale worker=4   # page and API on http://localhost:8000, 4 workers
# Workers on other machines join by running the same image with FACEFIT_REDIS_URL pointing here
# and the same models mounted at /models.

x-facefit-env: &facefit-env
  FACEFIT_REDIS_URL: redis://redis:6379/0
  FACEFIT_MODEL_DIR: /models
  FACEFIT_QUEUE_NAME: fits
  FACEFIT_RESULT_STORE: redis            # or "filesystem" with FACEFIT_RESULT_DIR on a shared volume
  FACEFIT_MAX_UPLOAD_BYTES: "15728640"   # 15 MB
  FACEFIT_MAX_PIXELS: "40000000"         # 40 megapixels
  FACEFIT_JOB_TIMEOUT: "900"
  FACEFIT_RESULT_TTL: "86400"
  FACEFIT_FIT_THREADS: "0"               # a job takes two threads when two CPUs are free as it starts

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]   # queued jobs survive a Redis restart
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: facefit:latest
    command: ["facefit", "serve"]
    environment:
      <<: *facefit-env
      FACEFIT_HOST: 0.0.0.0
      FACEFIT_PORT: "8000"
      FACEFIT_WORKERS: "2"                # uvicorn processes
      # API keys (optional; without them anybody who reaches the port may use the API):
      # FACEFIT_API_KEYS_FILE: /run/secrets/facefit-api-keys   # one key per line
      # FACEFIT_MAX_ACTIVE_FITS_PER_KEY: "10"
    ports:
      - "8000:8000"
    volumes:
      - ./models:/models:ro               # the API reads model names and sizes only
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build: .
    image: facefit:latest
    command: ["facefit", "worker"]
    environment:
      <<: *facefit-env
    volumes:
      - ./models:/models:ro
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      disable: true                       # the image's check is the API's /healthz
    # SIGTERM asks RQ for a warm shutdown (finish the running fit); after the grace period Docker
    # kills it and the job is re-queued once by the heartbeat clean-up
    stop_grace_period: 2m
    restart: unless-stopped
    # no container_name and no ports, so `--scale worker=N` works

volumes:
  redis-data:
