# facefit — everyday commands. `make demo` on a fresh machine installs, builds the model and fits a photo.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
SHARED ?= ../shared
MODELS ?= models
WEB     = service/web
VENDOR  = service/static/vendor
export FACEFIT_SHARED ?= $(abspath $(SHARED))
export FACEFIT_MODEL_DIR ?= $(abspath $(MODELS))

.PHONY: setup model demo test bench openapi serve worker clean

setup: $(VENV)/.installed $(VENDOR)/.copied

## the page's and /docs' JavaScript (three.js, Swagger UI) from npm, copied into the package so that
## nothing is loaded from a CDN at run time (service/routes/page.py)
$(VENDOR)/.copied: $(WEB)/package-lock.json
	@command -v npm >/dev/null 2>&1 || { echo "make setup: npm is needed for the web page's assets (apt-get install -y npm)"; exit 1; }
	npm ci --prefix $(WEB) --ignore-scripts --silent --no-audit --no-fund
	sh $(WEB)/copy-vendor.sh $(WEB)/node_modules $(VENDOR)

$(VENV)/.installed: pyproject.toml tools/gltf-validate/package-lock.json
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	# the Khronos glTF validator (npm) checks exported meshes in the tests (they skip without it, fail in CI)
	if command -v npm >/dev/null 2>&1; then npm ci --prefix tools/gltf-validate --silent --no-audit --no-fund; fi
	touch $@

## the morphable models (build outputs, git-ignored). default = the NICP-registered model, which
## fits the dev benchmark best (README, "Model building"); resample = the paper's patch resampling.
## Both with the ICT-FaceKit expression space (docs/model.md, "Expressions"); a model file made
## before it gets one with `facefit model add-expressions IN OUT` (seconds, identity unchanged).
model: $(MODELS)/default.npz $(MODELS)/resample.npz

$(MODELS)/default.npz: | setup
	$(VENV)/bin/facefit model build $(SHARED)/data/scans --method nricp --expressions ict --out $@

$(MODELS)/resample.npz: | setup
	$(VENV)/bin/facefit model build $(SHARED)/data/scans --method resample --expressions ict --out $@

## the main job: fit one benchmark photo, print where the mesh is
demo: setup model
	$(VENV)/bin/facefit fit $(SHARED)/data/benchmark/dev/face_00_frontal.jpg \
	    --landmarks $(SHARED)/data/benchmark/dev/face_00_frontal.pts --out out/demo

test: setup
	$(PY) -m pytest -q

bench: setup model
	$(VENV)/bin/facefit bench

openapi: setup
	$(PY) -m service.openapi_export openapi/openapi.json

serve: setup model
	$(VENV)/bin/facefit serve

worker: setup model
	$(VENV)/bin/facefit worker

clean:
	rm -rf $(VENV) out build *.egg-info $(VENDOR) $(WEB)/node_modules
