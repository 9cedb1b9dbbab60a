# `make demo` and `make test` set everything up from nothing: .venv, torch (CPU), the project.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
# CPU build from local disk here; plain `torch` would pull a multi-GB CUDA build. On a Jetson
# install NVIDIA's JetPack wheel instead and run `pip install -e '.[perception,jetson]'`.
TORCH  ?= torch==2.13.0
# Extras installed with the project. Core-only check on another Python, without torch:
#   make test PYTHON=python3.10 VENV=.venv310 TORCH= EXTRAS=onnx,dev
# scale = Ray (about 250 MB, no torch) for `vcas hil sweep --engine ray` and its tests.
EXTRAS ?= perception,onnx,dev,scale
# MF4 traces need asammdf, but python-can imports asammdf (and pandas) at `import can` whenever
# it is installed: +1 s and ~100 MB for every process. So it lives in a venv of its own, used
# only by the MF4 tests, and the main venv stays what a gateway runs.
MF4_VENV ?= .venv-mf4
MF4_TESTS := tests/test_trace_readers.py tests/test_trace_cli.py tests/test_hil_run.py

.PHONY: all venv mf4-venv demo test test-mf4 test-socketcan bench clean

all: test

$(VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(if $(TORCH),$(PIP) install -q --disable-pip-version-check $(TORCH))
	$(PIP) install -q --disable-pip-version-check -e '.[$(EXTRAS)]'
	touch $@

venv: $(VENV)/.installed

$(MF4_VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(MF4_VENV)
	$(MF4_VENV)/bin/python -m pip install -q --disable-pip-version-check -e '.[mf4,dev]'
	touch $@

mf4-venv: $(MF4_VENV)/.installed

demo: venv
	$(VENV)/bin/vcas hil run ccrs --set ego_speed_kmh=40 --out out/demo

# TEST_ARGS: extra pytest arguments (.ci/run passes --ignore for the files its coverage gate
# runs anyway, so that CI runs every test once)
TEST_ARGS ?=
test: venv test-mf4
	$(PY) -m pytest -m "not socketcan" -q $(TEST_ARGS)

# the MF4 tests (skipped in the main venv, which has no asammdf)
test-mf4: mf4-venv
	$(MF4_VENV)/bin/python -m pytest -m "not socketcan" -q -p no:cacheprovider -k mf4 $(MF4_TESTS)

# SocketCAN suite: needs a kernel with vcan0; on this machine run it inside the guest.
# Every test has 60 s (pytest-timeout's SIGALRM also interrupts a recv() blocked in the kernel,
# and the run goes on to name the test); the session stops after the test running at 420 s, with
# its summary (so by 480 s plus the boot); the guest itself is killed at VCANVM_TIMEOUT. The
# suite takes about 50 s in the guest.
# pytest's exit 5 (no test selected) is a failure here: the suite is never empty.
VCANVM         ?= ../shared/tools/run-in-vcan-vm.sh
VCANVM_TIMEOUT ?= 600
SOCKETCAN_TEST_TIMEOUT_S ?= 60
test-socketcan: venv
	@VCANVM_TIMEOUT=$(VCANVM_TIMEOUT) bash $(VCANVM) $(PY) -m pytest -m socketcan -q -p no:cacheprovider \
	    --timeout $(SOCKETCAN_TEST_TIMEOUT_S) --timeout-method signal --session-timeout 420; rc=$$?; \
	case $$rc in \
	  5) echo "test-socketcan: no SocketCAN test was selected (pytest exit 5)" >&2 ;; \
	  124) echo "test-socketcan: the guest timed out after $(VCANVM_TIMEOUT) s" >&2 ;; \
	esac; exit $$rc

bench: venv
	$(PY) bench/can_latency.py
	$(PY) bench/tracking.py
	$(PY) bench/trace_speed.py
	$(PY) bench/hil_speed.py
	$(PY) bench/perception.py

clean:
	rm -rf $(VENV) $(MF4_VENV) out build *.egg-info .pytest_cache
