# Two commands: `make demo` and `make test`. Both create .venv and install what they need.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean browser

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[ur,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/localcal demo

# The report's page is checked in headless Chromium: installed from Debian's packages when it is missing and
# this user may install packages (CI runs as root); elsewhere that one test is skipped, and says so.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing Debian's chromium for the report's browser check"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	      || echo "could not install chromium: the browser check of the report will be skipped"; \
	  else echo "no chromium and no root: the browser check of the report will be skipped"; fi; }

# pytest on two workers (pytest-xdist): many tests wait on simulator processes and terminals
test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -n 2

bench: $(STAMP)
	$(BIN)/python bench/bench_calib.py
	$(BIN)/python bench/bench_link.py
	$(BIN)/python bench/bench_report.py
	$(BIN)/python bench/bench_plan.py
	$(BIN)/python bench/bench_campaign.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
