# The two commands: `make demo` and `make test`. Everything else is set-up they need
# (and `make test-fast`, `make lint`: the inner loop while editing).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: test test-long test-fast lint demo bench venv clean certs

venv: $(STAMP)

# (service/setup.py and the C source too: the editable install builds the compiled chain in place,
# and only a reinstall rebuilds it)
$(STAMP): protocol/pyproject.toml device_sim/pyproject.toml service/pyproject.toml service/setup.py \
	service/src/solenoid_service/estimate/_chain.c bench/pyproject.toml client/pyproject.toml requirements-dev.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ./protocol -e ./device_sim -e './service[monitor,plot]' -e ./bench -e ./client -r requirements-dev.txt
	touch $@

# The whole suite runs in a private network namespace (loopback only, multicast
# routed to lo): cross-process CAN over udp_multicast and Zenoh on 127.0.0.1 can
# never reach another machine.
test: $(STAMP) lint
	tools/in-netns $(PY) -m pytest -q -ra $(PYTEST_ARGS) tests

# Everything, the tests marked `long` too (tests/conftest.py; README "The two commands" lists them):
# the exhaustive fault suite, the bench's fault and soak smoke rows, the second multi-host layout,
# the --self calibration on the simulator. 30 min or more on 2 cores; `make test` leaves them out.
test-long: $(STAMP) lint
	SOLENOID_LONG_TESTS=1 tools/in-netns $(PY) -m pytest -q -ra $(PYTEST_ARGS) tests

# The inner loop: the pure layers (protocol, DSP and estimation, plant, the client's pure parts,
# the service's stream/pipeline/command logic, the simulated firmware) without the tests marked
# `slow` (over ~3 s each). Under a minute; nothing opens a socket to anything, so no namespace.
FAST_TESTS := tests/protocol tests/service_dsp tests/sim_plant tests/client/test_client_pure.py \
	tests/service_core/test_ingest.py tests/service_core/test_pipeline_flags.py \
	tests/service_core/test_pipeline_invariants.py tests/service_core/test_commands.py \
	tests/service_core/test_carrier_quality.py tests/service_core/test_watchdog_flags.py \
	tests/service_core/test_session_latency.py \
	tests/sim_board/test_board_firmware.py tests/sim_board/test_decimation.py \
	tests/sim_board/test_truth_window_mean.py tests/sim_board/test_real_hardware.py
test-fast: $(STAMP)
	$(PY) -m pytest -q -ra -m "not slow" $(PYTEST_ARGS) $(FAST_TESTS)

# ruff (ruff.toml: lint and format, the whole tree) and mypy (mypy.ini).
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# One process: simulated board + service + live view over an in-process virtual
# CAN bus and loopback Zenoh (127.0.0.1, no multicast scouting). ~15 s.
demo: $(STAMP)
	$(PY) examples/demo.py $(DEMO_ARGS)

# The benchmark suite (bench/results/<row>.json + PNGs, then the README's results section from
# them), in the same private network namespace as `make test`: the end-to-end rows run solenoid-sim
# and solenoid-service as separate processes over udp_multicast CAN and loopback Zenoh.
# ~20-30 min; BENCH_ARGS=--short is the CI smoke mode, BENCH_ARGS="--rows ep,static" a subset.
BENCH_ARGS ?=
bench: $(STAMP)
	tools/in-netns $(VENV)/bin/solenoid-bench $(BENCH_ARGS)
	test ! -f bench/results/summary.json || $(PY) bench/make_readme_results.py

# A test CA and the certificates of the secured Zenoh deployment (deploy/zenoh/, deploy/README.md
# "Securing a deployment"): router, service, controller, viewer, rogue, and a wrong-CA impostor.
CERTS_DIR ?= out/certs
certs: $(STAMP)
	$(PY) tools/make_certs.py $(CERTS_DIR)

clean:
	rm -rf $(VENV) .pytest_cache
