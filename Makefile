# The two commands of the README. Both set everything up first (apt as root, .venv).
PY := .venv/bin/python
CONFIG ?= config/box-5cam.toml

.PHONY: setup run test test-fast train-env snapshot bench clean

setup:
	bash deploy/bootstrap.sh

run: setup
	.venv/bin/appliance run --config $(CONFIG) $(ARGS)

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

test-fast: setup
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

train-env:
	VENV=.venv-train bash deploy/bootstrap.sh --train

snapshot: setup
	.venv/bin/appliance snapshot --out docs/simulated-box.png

bench: setup
	.venv/bin/appliance bench pipeline

clean:
	rm -rf .venv .venv-train .pytest_cache
