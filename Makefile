# The two set-up commands of the README: `make demo` (main job) and `make test` (the suite).
# Each bootstraps .venv/ when it is missing or older than pyproject.toml.
PY := .venv/bin/python
SPEED ?= 5

.PHONY: demo test test-fast test-slow test-px4 test-ardupilot bench clean

.venv/stamp: pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch .venv/stamp

demo: .venv/stamp
	$(PY) -m ground_station.cli demo --speed-factor $(SPEED)

# The fast tests on both cores (pytest-xdist), the real-process tests two at a time, then the
# `serial` ones alone: their fleets fly against time or accuracy bounds, and two fleets sharing
# two cores would slow each other down.
test: test-fast
	$(PY) -m pytest -q -m "sitl and not serial and not slow and not px4 and not ardupilot" -n 2
	$(PY) -m pytest -q -m "sitl and serial and not slow and not px4 and not ardupilot"

test-fast: .venv/stamp
	$(PY) -m pytest -q -m "not sitl and not px4 and not ardupilot" -n 2

# The rest of the crash matrix and the outages (docs/design.md §11): minutes more than the
# suite's 10 on two cores.
test-slow: .venv/stamp
	$(PY) -m pytest -q -m "slow and not px4 and not ardupilot"

# Against real PX4 SITL with SIH (docs/guide/real-drones.md): PX4_DIR=/path/to/PX4-Autopilot make test-px4.
# Without PX4_DIR every test says so and is skipped.
test-px4: .venv/stamp
	$(PY) -m pytest -q -rs -m px4

# Against real ArduCopter SITL: AP_DIR=/path/to/ardupilot make test-ardupilot (docs/guide/real-drones.md).
# Without AP_DIR every test says so and is skipped.
test-ardupilot: .venv/stamp
	$(PY) -m pytest -q -rs -m ardupilot

# Every benchmark, one after the other, through the runner (`python -m benchmarks --list` says what
# each measures; fly_vs_sim alone flies 12 real flights). BENCH_CSV=DIR also writes each one's
# tables as CSV, DIR/NAME.csv (benchmarks/common.py).
BENCHMARKS := sitl_speed sim_speed sim_scaling loss_errors fly_latency fly_scaling fly_receive fly_tick \
	mavlink_codec spaced_frames conditions fly_vs_sim lossy_links recording_cost soak

bench: .venv/stamp
	for b in $(BENCHMARKS); do $(PY) -m benchmarks $$b $(if $(BENCH_CSV),--csv $(BENCH_CSV)/$$b.csv) || exit 1; done

clean:
	rm -rf .venv runs .pytest_cache
