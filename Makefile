# make demo: set up everything, then run the main job on the bundled example.
# make test: set up everything, then run the linter and the tests.
VENV ?= .venv
export VENV

.PHONY: setup demo test lint bench clean

setup:
	bash scripts/setup.sh

demo: setup
	$(VENV)/bin/intertrack synth --out runs/demo/procigen --sequences 2 --categories box,chair
	for s in runs/demo/procigen/train/*/; do $(VENV)/bin/intertrack synth preview $$s; done
	$(VENV)/bin/intertrack synth-summary runs/demo/procigen
	$(VENV)/bin/intertrack track runs/demo/procigen/train/00000_box_carry --out runs/demo/track --hdm.steps 10 --hdm.stage2-steps 5 --human.steps 200
	$(VENV)/bin/intertrack explain-metrics --out runs/demo/metrics

test: setup lint
	$(VENV)/bin/python -m pytest -q

lint:
	$(VENV)/bin/ruff check src tests benchmarks

bench: setup
	$(VENV)/bin/python benchmarks/bench_ops.py
	$(VENV)/bin/python benchmarks/bench_synth.py

clean:
	rm -rf runs .pytest_cache .ruff_cache
