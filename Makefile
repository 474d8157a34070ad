# kdfplus-pl: the two commands of the README, and a few helpers.
#   make demo   set up .venv and run the main job (4-step protocol on the embedded synthetic benchmark)
#   make test   set up .venv and run the test suite (what CI runs)
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
# torch first, pinned to the release these machines hold as a CPU build: the package's own
# range (torch>=2.11,<2.15) is then already satisfied and pip never pulls a CUDA wheel.
TORCH  ?= torch==2.13.0

.PHONY: help setup demo test bench clean

help:  ## list the targets
	@grep -E '^[a-z]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/'

$(BIN)/kdfplus-train: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[dev]"
	@touch $@

setup: $(BIN)/kdfplus-train  ## create .venv with the package and its test tools

demo: setup  ## run the main job: fine-tuning on the 4-step synthetic protocol (about 10 min on 2 cores)
	WANDB_MODE=$${WANDB_MODE:-disabled} $(BIN)/kdfplus-train experiment=demo

test: setup  ## run the test suite
	WANDB_MODE=disabled $(BIN)/pytest --durations=15

bench: setup  ## print training throughput and neighbour-search ratios
	$(BIN)/python benchmarks/throughput.py
	$(BIN)/python benchmarks/neighbour_search.py

clean:  ## remove outputs and prepared data (not the venv)
	rm -rf outputs data_cache
