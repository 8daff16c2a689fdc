# Spectral Human — the two commands a user needs are `make reconstruct` and `make test`.
# Both create .venv on first use (about a minute) and do nothing more while it is current.

PYTHON  ?= python3
VENV    := .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
DATASET ?= synthetic
JOBS    ?= 2
UNTIL   ?=
SET     ?=
ARGS    ?=

RUN_ARGS := $(DATASET) -j $(JOBS) $(if $(UNTIL),--until $(UNTIL)) $(foreach s,$(SET),--set $(s)) $(ARGS)

.PHONY: all reconstruct reconstruct-oracle status test test-fast bench train clean distclean venv body-extra

all: reconstruct

venv: $(STAMP)

# torch first, pinned: it is the CPU build this machine keeps on disk (any other torch is a
# CUDA download of several GB); then the project and its dependencies, editable.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check "torch==2.13.0"
	$(PY) -m pip install -q --disable-pip-version-check -e ".[test]"
	@touch $(STAMP)

# The system: normal maps predicted from the image by the shipped network (normals.source=network).
reconstruct: $(STAMP)
	@start=$$(date +%s); $(PY) -m pipeline run $(RUN_ARGS); rc=$$?; \
	  echo "make reconstruct: $$(( $$(date +%s) - start )) s"; exit $$rc

# The ablation: normal maps rendered from the ground-truth scan (the upper bound of the geometry).
# Its report sits beside the image run's: reports/<dataset>/ then shows both tables.
reconstruct-oracle: $(STAMP)
	@start=$$(date +%s); $(PY) -m pipeline run $(RUN_ARGS) --set normals.source=render; rc=$$?; \
	  echo "make reconstruct-oracle: $$(( $$(date +%s) - start )) s"; exit $$rc

# The optional person detector of the body stage (a plain photo: mask, keypoints, body fit).
# mediapipe 0.10.21 is the last release whose wheel carries its models; its metadata pins
# numpy<2, which the project cannot take, so it goes in without its dependencies and these are
# the ones `import mediapipe` needs (pyproject's [body] extra, less mediapipe itself).
body-extra: $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check --no-deps mediapipe==0.10.21 "protobuf>=4.25.3,<5" absl-py "attrs>=19.1" "flatbuffers>=2.0"
	$(PY) -c "import mediapipe; mediapipe.solutions.pose; print('mediapipe', mediapipe.__version__, 'ready')"

status: $(STAMP)
	$(PY) -m pipeline status $(DATASET)

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	@set -e; for b in bench/[a-z]*.py; do n=$$(basename $$b .py); \
	  [ "$$n" = common ] && continue; echo "== bench/$$n.py"; $(PY) -m bench.$$n; done

train: $(STAMP)
	$(PY) -m stages.normals.train $(ARGS)

clean:
	rm -rf cache reports bench/results/*.json .pytest_cache

distclean: clean
	rm -rf $(VENV)
