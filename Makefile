# Quick start: `make demo` and `make test`. Both create .venv when it is missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

# A stamp is trusted only while its venv still imports afford from this checkout: a venv cut short
# (killed before pip was installed) or a moved checkout (the editable install points at the old path)
# is installed again.
ifneq ($(wildcard $(STAMP)),)
ifneq ($(shell $(BIN)/python -c 'import afford, os, sys; sys.exit(not afford.__file__.startswith(os.path.realpath("src")))' 2>/dev/null && echo ok),ok)
$(shell rm -f $(STAMP))
endif
endif

.PHONY: demo test bench lint clean-venv

$(STAMP): requirements.lock pyproject.toml
	@test -x $(BIN)/pip || $(PYTHON) -m venv --clear $(VENV)
	# torch first and alone, so pip takes the local CPU wheel instead of a CUDA build.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/afford demo $(if $(QUICK),--quick,)

# One math thread per test worker: two workers x two threads on two cores slows small convolutions ~50x.
test: $(STAMP)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python -m pytest -n 2 --timeout 600 $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python bench/run.py $(if $(ONLY),--only $(ONLY),) $(if $(QUICK),--quick,)

lint: $(STAMP)
	$(BIN)/ruff check src tests bench

clean-venv:
	rm -rf $(VENV)
