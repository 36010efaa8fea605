# vfmav: the two set-up commands are `make demo` and `make test`; both create .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv bytecode test lint browser demo bench soak faults rover real clean

venv: $(STAMP)

# the project's bytecode, written once (a shell with PYTHONDONTWRITEBYTECODE set compiles every
# module again at each start: some 0.13 s of `vfmav demo`); compileall skips what is current
bytecode: venv
	@$(BIN)/python -m compileall -q -j0 vfmav sitl

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

lint: venv
	$(BIN)/ruff check vfmav sitl tests benchmarks
	$(BIN)/mypy

test: lint browser
	$(BIN)/python -m pytest -q

# the report's test opens its page in a real headless browser: Debian's chromium
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || { \
	  echo "installing chromium (apt) for the report's browser test"; \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get install -y -qq chromium >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq chromium; }; }

demo: bytecode
	$(BIN)/vfmav demo configs/paper_path_following.yaml --lockstep --out out/

bench: bytecode
	$(BIN)/python benchmarks/bench.py

soak: venv
	$(BIN)/python benchmarks/soak.py

faults: venv
	$(BIN)/python benchmarks/faults_table.py

rover: venv
	$(BIN)/python benchmarks/rover_table.py

# the real autopilots' SITLs, built outside the project (README: make real):
# ARDUPILOT_ROOT=~/sitl/ap/ardupilot PX4_ROOT=~/sitl/px4/px4 make real
real: venv
	$(BIN)/python benchmarks/real_autopilot.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
