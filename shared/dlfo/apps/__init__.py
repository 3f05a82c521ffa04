"""The commands (``dlfo ...``): the top layer, composing services, learning and runtime."""

from pathlib import Path

#: The repository root (``deploy/`` with its profiles and router configs lies there).
REPO_ROOT = Path(__file__).resolve().parents[3]
