# Two commands: `make demo` and `make test`. Both create .venv and install what they need.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[ur,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/localcal demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/bench_calib.py
	$(BIN)/python bench/bench_link.py
	$(BIN)/python bench/bench_report.py
	$(BIN)/python bench/bench_plan.py
	$(BIN)/python bench/bench_campaign.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
