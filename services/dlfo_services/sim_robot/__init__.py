"""The simulated robot service (MuJoCo)."""
