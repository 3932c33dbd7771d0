# The two commands of the product (see README):
#   make serve   set up on a fresh machine and serve the shipped models on :8000
#   make test    set up on a fresh machine and run the test suite
# and the quick local loop:
#   make test-fast  the suite without the tests marked slow (pyproject.toml's markers)
#   make test-all   the suite with the heavy tests make test leaves out
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# Locks: every package pinned with its hashes, so a fresh machine (and the image, from
# requirements.lock) installs the same bits; pip installs them, nothing resolves at setup.
DEV_LOCK := requirements-dev.lock
RUN_LOCK := requirements.lock
PIP_LOCK := requirements-pip.lock
# Where the torch==2.13.0+cpu wheel is found when locking (this machine's pip find-links).
TORCH_WHEELS ?= /opt/wheels
LOCK_FLAGS := --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
	--find-links $(TORCH_WHEELS) --custom-compile-command "make lock" --quiet

.PHONY: setup serve test test-fast test-all lint lock train-z bench full-tables clean

$(STAMP): pyproject.toml $(DEV_LOCK) $(PIP_LOCK)
	@command -v $(PY) >/dev/null || { echo "need $(PY) on PATH"; exit 1; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r $(PIP_LOCK)
	# pinned and hash-checked, torch as its CPU build (an open range pulls multi-GB CUDA wheels)
	$(BIN)/python -m pip install -q --require-hashes -r $(DEV_LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	@$(BIN)/python -m pip check || { echo "$(DEV_LOCK) lacks what pyproject.toml needs: run make lock"; exit 1; }
	touch $(STAMP)

# After changing a dependency in pyproject.toml or requirements.in (needs PyPI). uv only
# writes the locks; it is not part of what they install.
UV_VERSION := 0.13.15
lock:
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q uv==$(UV_VERSION)
	$(BIN)/uv pip compile pyproject.toml requirements.in --extra dev --extra ray $(LOCK_FLAGS) -o $(DEV_LOCK)
	$(BIN)/uv pip compile pyproject.toml requirements.in -c $(DEV_LOCK) $(LOCK_FLAGS) -o $(RUN_LOCK)

setup: $(STAMP)

serve: setup
	MUJOCO_GL=egl $(BIN)/python -m service

test: setup
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/hadolint Dockerfile
	$(BIN)/python -m service openapi --check
	MUJOCO_GL=egl $(BIN)/python -m pytest -q -m "not heavy"

# Everything, the heavy tests too (Docker's install replayed, Ray actors killed): ~5 min more.
test-all: setup
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

# The tests not marked slow, for the edit-test loop. make test runs the slow ones too (all
# but the heavy), with the checks above; `pytest -m slow` runs only the slow ones.
test-fast: setup
	MUJOCO_GL=egl $(BIN)/python -m pytest -q -m "not slow"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

train-z: setup
	$(BIN)/python -m trainer train --task rotate-z --steps 2000000 --out models/rotate-z

# #11's tables on the whole test set: a part a sequence (results/full/<seq>, 58,800 episodes,
# hours each), then the run that assembles them and runs nothing. Resumable at every point:
# SIGTERM to the running paper-tables keeps what ran and exits 75, which stops make; commit
# the part's paper_tables.{md,json,png,cases.jsonl.gz} and `make full-tables` goes on from
# there on any machine (a finished part costs a minute to re-read, and its files are left
# as they are). z-y-z also has the converge row (#12); the other parts have #11's rows only,
# less the closed-loop row, whose mode #36 removed (the committed parts keep it as history).
WORKERS ?= 2
FULL_ROWS := open,split,e2e-3,e2e-1
FULL_PARTS := zxz xyx xzx yxy yzy
full-tables: setup
	$(BIN)/python -m trainer paper-tables --sequences zyz --split-large --converge \
	  --reuse results,results/zyz-e2e --workers $(WORKERS) --no-progress --out results/full/zyz
	for s in $(FULL_PARTS); do \
	  $(BIN)/python -m trainer paper-tables --sequences $$s --rows $(FULL_ROWS) --reuse results \
	    --workers $(WORKERS) --no-progress --out results/full/$$s || exit $$?; done
	$(BIN)/python -m trainer paper-tables --rows $(FULL_ROWS) --workers $(WORKERS) --no-progress \
	  --reuse $(subst $(space),$(comma),$(foreach s,zyz $(FULL_PARTS),results/full/$(s))) \
	  --out results/full

comma := ,
space := $(subst ,, )

bench: setup
	$(BIN)/python benchmarks/bench_env.py
	$(BIN)/python benchmarks/bench_train.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
