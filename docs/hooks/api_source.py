"""MkDocs hook: the source tree of the installed ``torchrl_lcbt`` namespace, for the API reference.

The repository keeps ``envs/`` and ``trainers/`` beside ``torchrl_lcbt/`` and installs them as
``torchrl_lcbt.envs`` and ``torchrl_lcbt.trainers`` (``package-dir`` in ``pyproject.toml``).
mkdocstrings reads sources statically and cannot follow that mapping, so this hook links the three
folders into one package tree under ``build/api-src/`` (the handler's search path in ``mkdocs.yml``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TREE = ROOT / "build" / "api-src"
SUBPACKAGES = {"envs": ROOT / "envs", "trainers": ROOT / "trainers"}


def on_startup(command, dirty):
    # At startup, before mkdocstrings reads its handler's search paths (in its own on_config).
    package = TREE / "torchrl_lcbt"
    if TREE.exists():
        shutil.rmtree(TREE)
    package.mkdir(parents=True)
    for entry in (ROOT / "torchrl_lcbt").iterdir():
        if entry.name != "__pycache__":
            os.symlink(entry, package / entry.name)
    for name, folder in SUBPACKAGES.items():
        os.symlink(folder, package / name)
