"""The installed layout: one top-level package, a lean core, and CLIs that other folders cannot shadow."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAINING_ONLY = ("wandb", "matplotlib", "tqdm")
IGNORED = (".git", ".venv", "build", "runs", "site", "wandb", "*.egg-info", "__pycache__")


def run_python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300
    )


@pytest.mark.slow
def test_packaging_wheel_has_one_top_level_package(tmp_path):
    """The wheel installs torchrl_lcbt only: envs and trainers live inside it."""
    # Built without isolation (no download): the installed setuptools must read pyproject's license.
    pytest.importorskip("setuptools", minversion="77")
    # Built from a copy of the sources: setuptools reuses a build/ folder, which may hold stale files.
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*IGNORED))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation"]
        + ["-q", "-w", str(tmp_path / "dist")],
        check=True,
        capture_output=True,
        timeout=300,
        cwd=tmp_path,
    )
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        (top_level,) = [name for name in names if name.endswith("top_level.txt")]
        assert archive.read(top_level).decode().split() == ["torchrl_lcbt"]
    roots = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert roots == {"torchrl_lcbt"}
    for module in ("torchrl_lcbt/envs/slider.py", "torchrl_lcbt/trainers/cli.py"):
        assert module in names


def test_packaging_folders_named_envs_and_trainers_do_not_disturb(tmp_path):
    """A working folder with its own envs/ and trainers/ packages leaves our imports and CLI alone."""
    for name in ("envs", "trainers"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text("raise ImportError('the wrong package')\n")
    done = run_python(
        "import torchrl_lcbt.envs, torchrl_lcbt.trainers.run, torchrl_lcbt.trainers.reproduce\n"
        "print(torchrl_lcbt.envs.make_env('slider').batch_size)",
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    cli = shutil.which("lcbt-train", path=str(Path(sys.executable).parent))
    done = subprocess.run(
        [cli, "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0 and "usage" in done.stdout, done.stderr


def test_packaging_no_top_level_envs_or_trainers(tmp_path):
    """Outside the repository, `import envs` and `import trainers` find nothing of ours."""
    for name in ("envs", "trainers"):
        done = run_python(f"import {name}", tmp_path)
        assert done.returncode != 0 and "ModuleNotFoundError" in done.stderr, done.stderr


def test_packaging_core_import_needs_no_training_extra(tmp_path):
    """import torchrl_lcbt works with wandb, matplotlib and tqdm made unimportable."""
    code = (
        # As if they were not installed: the path finder does not find them.
        "import sys, importlib.machinery as machinery\n"
        "find = machinery.PathFinder.find_spec\n"
        "def find_spec(name, path=None, target=None):\n"
        f"    if name.split('.')[0] in {TRAINING_ONLY!r}:\n"
        "        return None\n"
        "    return find(name, path, target)\n"
        "machinery.PathFinder.find_spec = staticmethod(find_spec)\n"
        "import torchrl_lcbt, torchrl_lcbt.envs\n"
        "from torchrl_lcbt import LCBTAttack, OracleAttack, LCBT\n"
        f"print(sorted(m for m in {TRAINING_ONLY!r} if m in sys.modules))\n"
    )
    done = run_python(code, tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_packaging_core_import_adds_no_training_module(tmp_path):
    """With everything installed, torchrl_lcbt imports none of the four beyond what torch imports.

    (torch.hub imports tqdm whenever it is installed, so the comparison is with torch's own imports.)
    """
    code = (
        "import sys, torch, torchrl, tensordict, gymnasium, numpy\n"
        f"before = {{m for m in {TRAINING_ONLY!r} if m in sys.modules}}\n"
        "import torchrl_lcbt, torchrl_lcbt.envs\n"
        f"print(sorted({{m for m in {TRAINING_ONLY!r} if m in sys.modules}} - before))\n"
    )
    done = run_python(code, tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_packaging_no_source_or_page_imports_the_folders_by_their_names():
    """Code, docstring examples and pages import ``torchrl_lcbt.envs`` / ``torchrl_lcbt.trainers``:
    ``from envs import ...`` works only where the repository's root is on ``sys.path`` (as
    ``python -m pytest`` run from it puts it), not for an installed package."""
    import re

    bare = re.compile(r"^\s*(>>> |\.\.\. )?(from (envs|trainers)[ .]|import (envs|trainers)\b)")
    found = []
    for folder in ("torchrl_lcbt", "envs", "trainers", "benchmarks", "docs", "tests"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix not in (".py", ".md") or "__pycache__" in path.parts:
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if bare.match(line):
                    found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    for line_number, line in enumerate((ROOT / "README.md").read_text().splitlines(), 1):
        if bare.match(line):
            found.append(f"README.md:{line_number}: {line.strip()}")
    assert not found, "\n".join(found)
