# Two commands do everything on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= ../shared/data
RUN ?= runs/demo

.PHONY: venv demo test bench lint format clean

venv: $(STAMP)

$(STAMP): requirements.lock requirements-dev.lock pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -r requirements.lock -r requirements-dev.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: venv
	$(BIN)/msn-backend demo --data $(DATA) --run-dir $(RUN) --overwrite

test: venv
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: venv
	@for g in sphere2500/sphere2500.g2o parking-garage/parking-garage.g2o smallGrid3D/smallGrid3D.g2o; do \
		$(BIN)/msn-backend bench pgo $(DATA)/posegraphs/$$g --repeat 3 --json | tail -n 1; \
	done
	@$(BIN)/msn-backend bench transport $(DATA)/posegraphs/sphere2500/sphere2500.g2o --repeat 3 --json | tail -n 1
	@for s in 00 05; do \
		$(BIN)/msn-backend bench loops $(DATA)/trajectories/kitti_odometry_gt/$$s.txt --outliers 0.5 --json | tail -n 1; \
	done
	@for s in 1 3; do \
		$(BIN)/msn-backend bench tracking $(DATA)/rgbd/open3d_livingroom1_clean_micro --stride $$s --json | tail -n 1; \
	done
	@$(BIN)/msn-backend bench mapping $(DATA)/rgbd/open3d_livingroom1_clean_micro --budget-s 600 --json | tail -n 1

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
