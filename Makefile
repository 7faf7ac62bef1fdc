# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Each creates .venv and installs into it when missing (torch's CPU wheel first, so that no
# CUDA build is pulled in), then runs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
OUT    ?= runs/demo
# the wheel smoke test: built into build/wheel, installed into the fresh venv build/wheel-venv
WHEEL_DIR  := build/wheel
WHEEL_VENV := build/wheel-venv

.PHONY: install demo test test-all lint bench clean wheel-smoke docs bench-venvs

$(STAMP): pyproject.toml setup.py
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet torch==2.13.0 -e '.[dev,ray,integrations,docs]'
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/swarm demo --out $(OUT)

# ruff, the test suite (the `integrations` group with the real client libraries included),
# then a wheel installed into a fresh venv and used from outside the checkout
test: $(STAMP)
	$(BIN)/python -m ruff check .
	$(BIN)/python -m pytest -q
	$(MAKE) --no-print-directory docs
	$(MAKE) --no-print-directory wheel-smoke

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ""

# the documentation site, strict: a broken link, a missing page or an unresolved API name fails
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict --quiet

# A plain (non-editable) install, as a new user gets it: build the wheel, install it with torch's
# CPU wheel (pinned, from disk) into a fresh venv, run tests/integrations/wheel_smoke.py from an
# empty folder outside the checkout. Fast: the venv gets no pip of its own (.venv's pip installs
# into it) and nothing is byte-compiled ahead; the env's decisions run eagerly (SWARM_NO_COMPILE: a
# cold torch.compile costs 1-2 minutes, and the suite tests the compiled decision already).
wheel-smoke: $(STAMP)
	rm -rf build/lib build/bdist.* $(WHEEL_DIR) $(WHEEL_VENV)
	$(BIN)/python -m pip wheel --quiet --no-deps --no-build-isolation -w $(WHEEL_DIR) .
	$(PYTHON) -m venv --without-pip $(WHEEL_VENV)
	$(BIN)/python -m pip --python $(WHEEL_VENV)/bin/python install --quiet --no-compile torch==2.13.0 $(WHEEL_DIR)/*.whl
	@tmp=$$(mktemp -d) && cd $$tmp && \
	  SWARM_NO_COMPILE=1 $(CURDIR)/$(WHEEL_VENV)/bin/python - $(CURDIR) < $(CURDIR)/tests/integrations/wheel_smoke.py; \
	  rc=$$?; rm -rf $$tmp; exit $$rc

# the separate venvs of the benchmarks' peers (never project dependencies): mpe2 in .venv-bench
# (it sees the project's packages through a .pth), VMAS (legacy gym) in .venv-vmas
bench-venvs: $(STAMP)
	@test -x .venv-bench/bin/python || $(PYTHON) -m venv .venv-bench
	$(BIN)/python -c "import site; print(site.getsitepackages()[0])" > \
	  $$(.venv-bench/bin/python -c "import site; print(site.getsitepackages()[0])")/main_venv.pth
	.venv-bench/bin/python -m pip install --quiet mpe2
	@test -x .venv-vmas/bin/python || $(PYTHON) -m venv .venv-vmas
	.venv-vmas/bin/python -m pip install --quiet torch==2.13.0 vmas

# AgileRL and BenchMARL each in a venv of its own (benchmarks/clients/, docs/integrations.md):
# BenchMARL pins torchrl<0.12, AgileRL needs peft without declaring it; torch's CPU wheel first
.PHONY: client-venvs
client-venvs:
	@test -x .venv-agilerl/bin/python || $(PYTHON) -m venv .venv-agilerl
	.venv-agilerl/bin/python -m pip install --quiet torch==2.13.0
	.venv-agilerl/bin/python -m pip install --quiet torch==2.13.0 . 'agilerl==2.58.*' peft
	@test -x .venv-benchmarl/bin/python || $(PYTHON) -m venv .venv-benchmarl
	.venv-benchmarl/bin/python -m pip install --quiet torch==2.13.0
	.venv-benchmarl/bin/python -m pip install --quiet torch==2.13.0 torchvision==0.28.0 benchmarl==1.5.2 .
	@test -x .venv-skrl/bin/python || $(PYTHON) -m venv .venv-skrl
	.venv-skrl/bin/python -m pip install --quiet torch==2.13.0
	.venv-skrl/bin/python -m pip install --quiet torch==2.13.0 . 'skrl==2.1.*'

lint: $(STAMP)
	$(BIN)/python -m ruff check .

bench: $(STAMP)
	$(BIN)/swarm bench sim

clean:
	rm -rf $(VENV) runs build .pytest_cache .ruff_cache
