# facefit: one image for the API (`facefit serve`) and the workers (`facefit worker`).
#   docker build -t facefit .
# Models are not baked in: mount a folder of .npz models at FACEFIT_MODEL_DIR (/models).

# the page's JavaScript (three.js, Swagger UI) from npm, copied into the package: nothing from a CDN at run time
FROM node:20-slim AS web
WORKDIR /web
COPY service/web/package.json service/web/package-lock.json service/web/copy-vendor.sh ./
RUN npm ci --ignore-scripts --no-audit --no-fund && sh copy-vendor.sh node_modules /vendor

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# runtime libraries the opencv / dlib / numba wheels link against
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# the project and its dependencies (the dlib and numba wheels are prebuilt; face-recognition-models
# is a 100 MB source package of model files)
COPY pyproject.toml README.md ./
COPY engine ./engine
COPY service ./service
COPY --from=web /vendor ./service/static/vendor
COPY worker ./worker
COPY facefit ./facefit
RUN pip install .

RUN useradd --create-home --uid 1000 facefit && mkdir -p /models /results && chown facefit /models /results
USER facefit

ENV FACEFIT_MODEL_DIR=/models \
    FACEFIT_REDIS_URL=redis://redis:6379/0 \
    FACEFIT_HOST=0.0.0.0 \
    FACEFIT_PORT=8000
VOLUME ["/models"]
EXPOSE 8000

# the API's liveness; a worker container overrides the command (and needs no HTTP check)
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('FACEFIT_PORT', '8000'), timeout=2)" || exit 1

CMD ["facefit", "serve"]
