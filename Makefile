# The two set-up commands of the README: `make demo` (main job) and `make test` (the suite).
# Each bootstraps .venv/ when it is missing or older than pyproject.toml.
PY := .venv/bin/python
SPEED ?= 5

.PHONY: demo test bench clean

.venv/stamp: pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch .venv/stamp

demo: .venv/stamp
	$(PY) -m ground_station.demo --speed-factor $(SPEED)

test: .venv/stamp
	$(PY) -m pytest -q

bench: .venv/stamp
	$(PY) -m benchmarks.sitl_speed
	$(PY) -m benchmarks.sim_speed

clean:
	rm -rf .venv runs .pytest_cache
