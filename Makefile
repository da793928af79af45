# The two set-up commands of the README: `make demo` (main job) and `make test` (the suite).
# Each bootstraps .venv/ when it is missing or older than pyproject.toml.
PY := .venv/bin/python
SPEED ?= 5

.PHONY: demo test test-fast test-slow test-px4 bench clean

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
	$(PY) -m pytest -q -m "sitl and not serial and not slow and not px4" -n 2
	$(PY) -m pytest -q -m "sitl and serial and not slow and not px4"

test-fast: .venv/stamp
	$(PY) -m pytest -q -m "not sitl and not px4" -n 2

# The rest of the crash matrix and the outages (docs/design.md §11): minutes more than the
# suite's 10 on two cores.
test-slow: .venv/stamp
	$(PY) -m pytest -q -m "slow and not px4"

# Against real PX4 SITL with SIH (docs/guide/real-drones.md): PX4_DIR=/path/to/PX4-Autopilot make test-px4.
# Without PX4_DIR every test says so and is skipped.
test-px4: .venv/stamp
	$(PY) -m pytest -q -rs -m px4

# Every benchmark, one after the other (about an hour: fly_vs_sim flies 12 real flights).
bench: .venv/stamp
	$(PY) -m benchmarks.sitl_speed
	$(PY) -m benchmarks.sim_speed
	$(PY) -m benchmarks.sim_scaling
	$(PY) -m benchmarks.loss_errors
	$(PY) -m benchmarks.fly_latency
	$(PY) -m benchmarks.fly_scaling
	$(PY) -m benchmarks.fly_receive
	$(PY) -m benchmarks.fly_tick
	$(PY) -m benchmarks.mavlink_codec
	$(PY) -m benchmarks.spaced_frames
	$(PY) -m benchmarks.conditions
	$(PY) -m benchmarks.fly_vs_sim
	$(PY) -m benchmarks.lossy_links
	$(PY) -m benchmarks.recording_cost
	$(PY) -m benchmarks.soak

clean:
	rm -rf .venv runs .pytest_cache
