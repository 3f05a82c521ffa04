"""dlfo services: one thin process per module, started with ``dlfo run <name>``."""
