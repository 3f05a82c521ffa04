"""Package discovery for the folder-to-import mapping declared in pyproject.toml.

``shared/`` installs as ``dlfo`` and ``services/`` as ``dlfo.services``; every sub-folder with
an ``__init__.py`` becomes a sub-package, so adding a package needs no edit here.
"""

from pathlib import Path

from setuptools import setup

ROOT = Path(__file__).parent
MAPPING = {"dlfo": "shared", "dlfo.services": "services"}


def _packages() -> list[str]:
    found = []
    for name, folder in MAPPING.items():
        base = ROOT / folder
        for init in sorted(base.rglob("__init__.py")):
            rel = init.parent.relative_to(base)
            found.append(".".join([name, *rel.parts]) if rel.parts else name)
    return found


setup(packages=_packages(), package_dir=MAPPING)
