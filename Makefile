# Two entry points for a fresh machine: `make demo` and `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CORES  ?= $(shell nproc)
CONFIG ?= config/config.yaml

.PHONY: demo test lint docs venv system-deps bench clean-results readme-figure

demo: system-deps $(STAMP)
	$(BIN)/snakemake --cores $(CORES) --configfile $(CONFIG)
	@$(BIN)/semval summary --results results

test: system-deps $(STAMP) lint docs
	$(BIN)/python -m pytest

# ruff (config in pyproject.toml) and Snakemake's linter, both clean; `make test` runs them.
lint: $(STAMP)
	$(BIN)/ruff check semval tests bench
	$(BIN)/snakemake --lint --configfile $(CONFIG) > .lint.log 2>&1 || { cat .lint.log; exit 1; }
	@if grep -q "Lints for" .lint.log; then cat .lint.log; exit 1; fi
	@rm -f .lint.log

# The documentation site (mkdocs.yml) into .site/, strict: a broken link or anchor fails.
docs: $(STAMP)
	$(BIN)/mkdocs build --quiet

venv: $(STAMP)

# open3d's wheel needs libusb-1.0 at import time; install it with apt where we are root.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
	   (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)); \
	else echo "error: open3d needs libusb-1.0 (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)"; exit 1; fi

$(STAMP): envs/requirements.txt envs/requirements-test.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r envs/requirements-test.txt
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $(STAMP)

# The README's picture of the report (verdict panel and first top-down view), after `make demo`;
# needs Debian's chromium (apt-get install chromium).
readme-figure: $(STAMP)
	$(BIN)/semval screenshot --page results/report/index.html --output docs/report-at-a-glance.png \
	  --width 1400 --height 1250 --max-bytes 200000

bench: system-deps $(STAMP)
	$(BIN)/python bench/bench_workflow.py
	$(BIN)/python bench/bench_cluster.py

clean-results:
	rm -rf results/* .snakemake
	touch results/.gitkeep
