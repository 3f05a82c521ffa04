# dlfo: the two commands a user needs.
#   make demo   set up (first time) and run the whole pipeline in simulation
#   make test   set up (first time) and run the test suite
VENV ?= .venv
STAMP := $(VENV)/.installed

.PHONY: demo test setup bench clean

$(STAMP): pyproject.toml setup.py deploy/setup.sh
	VENV=$(VENV) ./deploy/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dlfo demo $(ARGS)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q $(ARGS)

bench: $(STAMP)
	for b in bus sim registration learner controller; do $(VENV)/bin/dlfo bench $$b --json | tail -1; done

clean:
	rm -rf $(VENV) out .pytest_cache
