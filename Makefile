# The two commands of the README: `make run` (the service) and `make test`.
# Both create the virtual environment and install on first use. Every pip install passes
# constraints.txt, which pins torch to the CPU build 2.13.0 (no CUDA download, ever).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
HOST ?= 127.0.0.1
PORT ?= 8000
WORKERS ?= 2

.PHONY: install run demo test lint openapi bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,test]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/harvest serve --host $(HOST) --port $(PORT) --workers $(WORKERS)

# The summary table on the terminal; the full report JSON in a temporary folder, not the checkout.
demo: $(STAMP)
	@out=$$(mktemp -d)/report.json; \
	$(BIN)/harvest evaluate --scenario preset:paper-4-targets --policy policies/paper-4-targets.safetensors \
	  --attack uniform pgd --epsilon 0.025 0.05 --episodes 100 --out $$out --summary > /dev/null && \
	echo "report JSON: $$out"

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

openapi: $(STAMP)
	$(BIN)/python -m service.export_openapi

bench: $(STAMP)
	$(BIN)/python benchmarks/evaluate_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
