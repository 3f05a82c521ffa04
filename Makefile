# dlfo: the two commands a user needs.
#   make demo   set up (first time) and run the whole pipeline in simulation
#   make test   set up (first time) and run the test suite
VENV ?= .venv
STAMP := $(VENV)/.installed
# rclpy (the ROS 2 bridge and its tests) loads the venv's ROS 2 libraries only with these set.
ROS2_ENV = LD_LIBRARY_PATH="$(abspath $(VENV))/lib$${LD_LIBRARY_PATH:+:$$LD_LIBRARY_PATH}" \
	AMENT_PREFIX_PATH="$(abspath $(VENV))"

.PHONY: demo test setup bench clean

$(STAMP): pyproject.toml deploy/setup.sh
	VENV=$(VENV) ./deploy/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(ROS2_ENV) $(VENV)/bin/dlfo demo $(ARGS)

# Tests in parallel: most wait on processes and the bus, so more workers than cores pay;
# those marked `exclusive` run alone (tests/conftest.py).
TEST_WORKERS ?= 4

# the layer contract (pyproject.toml [tool.importlinter]) and the linter first, then the
# suite, with its ten slowest tests
test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/ruff check shared services tests deploy
	$(ROS2_ENV) $(VENV)/bin/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=10 $(ARGS)

bench: $(STAMP)
	for b in bus sim registration skew learner controller ros2; do $(VENV)/bin/dlfo bench $$b --json | tail -1; done

clean:
	rm -rf $(VENV) out .pytest_cache
