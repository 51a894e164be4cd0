# Two entry points: `make demo` (install + reconstruct sample_data) and `make test` (install + tests).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test lint clean

$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
		(apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 || \
		echo "warning: could not install libusb-1.0-0 (needed by open3d)"; fi
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/aacvp reconstruct sample_data/synthetic_room --out work_out/demo; status=$$?; \
	$(BIN)/aacvp eval depth work_out/demo sample_data/synthetic_room/gt_depth; exit $$status

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" --durations=15 tests

lint: $(STAMP)
	$(BIN)/ruff check aacvp_cli tests benchmarks

clean:
	rm -rf work_out
