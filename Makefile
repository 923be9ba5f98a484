# make demo: set up everything, then run the main job on the bundled example.
# make test: set up everything, then run the linter and the tests.
VENV ?= .venv
export VENV

.PHONY: setup setup-test demo test lint bench clean

setup:
	bash scripts/setup.sh

setup-test:
	APT_EXTRA="chromium opencv-doc" bash scripts/setup.sh

demo: setup
	$(VENV)/bin/python scripts/demo.py

test: setup-test lint
	$(VENV)/bin/python -m pytest -q

lint:
	$(VENV)/bin/ruff check src tests benchmarks

bench: setup
	$(VENV)/bin/python benchmarks/bench_ops.py
	$(VENV)/bin/python benchmarks/bench_synth.py

clean:
	rm -rf runs .pytest_cache .ruff_cache
