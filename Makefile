# WANDA — two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell sha256sum pyproject.toml | cut -c1-12)
OUT ?= out
TASK ?= drop_trash
SEED ?= 0
# scale the demo job: make demo TRAJECTORIES=4 RESOLUTION=full
TRAJECTORIES ?=
RESOLUTION ?=

.PHONY: setup demo test lint typecheck services bench bench-e2e clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	rm -f $(VENV)/.installed-*
	touch $@

# Records a simulated source demo and runs the whole pipeline on it embedded (SQLite + local folder +
# in-process executor): ingest, reconstruct, configure, plan (with CSE), render, package, report.
demo: setup
	$(PY) -m wanda demo record --task $(TASK) --seed $(SEED) --out $(OUT)/source_demo --overwrite
	$(PY) -m wanda demo validate $(OUT)/source_demo
	$(PY) -m wanda demo info $(OUT)/source_demo > $(OUT)/source_demo_info.json
	$(PY) -m wanda demo preview $(OUT)/source_demo --out $(OUT)/source_demo_preview.png
	$(PY) -m wanda world export --layout 1 --out $(OUT)/world_layout1
	$(PY) -m wanda spec example --task $(TASK) $(if $(TRAJECTORIES),--trajectories-per-scene $(TRAJECTORIES)) \
	    $(if $(RESOLUTION),--resolution $(RESOLUTION)) > $(OUT)/spec.json
	rm -rf $(OUT)/run
	$(PY) -m wanda run --demo $(OUT)/source_demo --spec $(OUT)/spec.json --out $(OUT)/run
	@echo "wrote $(OUT)/source_demo (bundle, preview PNG), $(OUT)/source_demo.groundtruth, $(OUT)/world_layout1,"
	@echo "      $(OUT)/run: report.html + report.json, datasets under artifacts/package/00000/<robot>/lerobot_v3"
	@echo "      and lerobot_v2.1, previews artifacts/render/*/trajectory_*_preview.mp4, job.json, .wanda/ job state"

services:
	bash scripts/ensure_services.sh

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

typecheck: setup
	$(VENV)/bin/mypy

test: setup services lint typecheck
	$(VENV)/bin/pytest -m "not slow" -q --durations=20

bench: setup services
	$(PY) bench/kinematics.py
	$(PY) bench/api.py
	$(PY) bench/scaling.py

# make demo, timed: wall time and core-hours per data-hour by stage (last line JSON)
bench-e2e: setup
	$(PY) bench/e2e.py --task $(TASK) --out $(OUT)/bench_e2e

clean:
	rm -rf $(OUT) .pytest_cache .mypy_cache .ruff_cache
