# `make demo` builds .venv with the runtime dependencies and runs the demo; `make test` adds the test extra (pytest,
# ruff, the real MAVLink peers) and the optional ones, and runs the linter and the whole suite. Each step says what
# it does as it starts.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
RUNTIME := $(VENV)/.runtime
TESTDEPS := $(VENV)/.test
# The CPU build of torch: the DQN is small and trains on one core. On Linux the default index's wheel is the CUDA
# build (several GB of nvidia-* packages) that nothing here uses. If PyTorch's CPU index cannot be reached within
# the timeout, the default index (or a local wheel the pip configuration points at) serves instead.
TORCH := torch==2.13.0
TORCH_CPU_INDEX := https://download.pytorch.org/whl/cpu

.PHONY: demo test lint venv bench clean

$(RUNTIME): pyproject.toml
	@echo "== set-up: $(VENV) with the runtime dependencies (first time only: a few minutes and 1.4 GB, most of it torch)"
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	@echo "-- $(TORCH), CPU build, from $(TORCH_CPU_INDEX) (the default index if that is unreachable)"
	$(PIP) install --quiet --timeout 15 --retries 1 --index-url $(TORCH_CPU_INDEX) $(TORCH) \
	  || { echo "-- the CPU index failed: $(TORCH) from the default index"; $(PIP) install --quiet $(TORCH); }
	@echo "-- the project and its runtime dependencies (numpy, numba, pyyaml, rich, pymavlink, gymnasium, matplotlib)"
	$(PIP) install --quiet -e .
	touch $@

# Every optional extra too, so that the suite runs the tests of what they bring (Stable-Baselines3 on our env, the
# Ray executor, pyulog's flight logs) instead of skipping them. Listed here, so a change of the list installs again. (Numba, whose kernel
# the array engine's tests run, is a runtime dependency.)
$(TESTDEPS): $(RUNTIME) Makefile
	@echo "== set-up: the test extras: pytest, ruff, MAVSDK, MAVProxy, Stable-Baselines3, Ray, pyulog (first"
	@echo "   time only: ~2 min and 1.5 GB more, most of it MAVProxy's opencv and vtk and Ray)"
	$(PIP) install --quiet -e '.[test,bench,cluster,logs]'
	touch $@

venv: $(RUNTIME)

demo: $(RUNTIME)
	@echo "== 1/2 one GSRC run over real UDP sockets: BS -> proxy -> vehicle, 99 TTIs of 1 ms at time_scale 100"
	@echo "   (~10 s wall once the BS has loaded torch and armed the vehicle). Release error: actual minus scheduled"
	@echo "   release of each command frame, in emulated µs (the paper's clock) and wall µs (emulated x time_scale)."
	$(VENV)/bin/gsrc-mav up --scenario paper --scheme gsrc --seed 0
	@echo "== 2/2 1000 simulated runs per scheme in the discrete-event simulator (seed 0): MSE of Eq. 9 with its"
	@echo "   95 % CI, the change against TUCF, and the paper's own change (Fig. Comparison (c)) beside it."
	@echo "   paper-fit: the constants the paper leaves out (bandwidth B, the baselines' link) calibrated to its three"
	@echo "   reductions (gsrc-mav reproduce --calibrate; docs/reproduction.md):"
	$(VENV)/bin/gsrc-mav simulate --scenario paper-fit --scheme all --runs 1000
	@echo "   paper: the uncalibrated reading (our defaults for what the paper omits: B = 1 MHz, a single"
	@echo "   transmission for TUCF and VA-QOM):"
	$(VENV)/bin/gsrc-mav simulate --scenario paper --scheme all --runs 1000

lint: $(TESTDEPS)
	$(VENV)/bin/ruff check .

# The determinism tests once more on the AVX2 paths (docs/design.md §5): numpy with its AVX-512 kernels disabled (a
# CPU without them only warns) and torch on AVX2, so that a pin or cross-check holding on one SIMD path alone fails.
NO_AVX512 := NPY_DISABLE_CPU_FEATURES="AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL X86_V4" \
  ATEN_CPU_CAPABILITY=avx2
DETERMINISM := tests/test_trace_format.py tests/test_draws.py tests/test_proxy_link.py tests/test_radio.py \
  tests/test_vector_env.py tests/test_dqn_stacked.py \
  tests/test_array_engine.py::test_every_builtin_scheme_equals_the_event_engine_run_by_run

# pytest's exit code 5 (no test collected) fails like any other.
test: lint
	$(PY) -m pytest -q
	@echo "== the determinism tests again, numpy's AVX-512 kernels disabled and torch on AVX2"
	$(NO_AVX512) $(PY) -m pytest -q $(DETERMINISM)

bench: $(RUNTIME)
	$(VENV)/bin/gsrc-mav bench sim

clean:
	rm -rf $(VENV) build *.egg-info
