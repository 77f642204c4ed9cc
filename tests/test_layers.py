"""The layer contracts of pyproject.toml ``[tool.importlinter]`` hold: kernels import nothing of
ours, and a stage imports only the stages below it (every import counts, also those inside
functions).

import-linter finds a package by its folder. The editable install maps ``handtraj.kernels`` etc.
onto the repository's top-level folders without a ``handtraj/`` folder, so the check runs on a copy
of the sources laid out as installed (``handtraj/kernels``, ``handtraj/tensorpipe``, ...).

``python tests/test_layers.py`` prints import-linter's full report.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOP_LEVEL = ("kernels", "tensorpipe", "configs")

pytest.importorskip("importlinter", reason="import-linter is in the dev extra")


def installed_layout(root: Path) -> Path:
    """Copy our Python sources into ``root/handtraj/`` as the installed package lays them out."""
    package = root / "handtraj"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    for top in TOP_LEVEL:
        shutil.copytree(REPO / top, package / top, ignore=shutil.ignore_patterns("__pycache__", "*.yaml"))
    return root


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    # the copy first on sys.path: a regular package there wins over the editable install's mapping
    code = (f"import sys; sys.path.insert(0, {str(root)!r}); "
            "from importlinter.cli import lint_imports_command; sys.argv = ['lint-imports', "
            f"{str(REPO / 'pyproject.toml')!r}, '--no-cache']; lint_imports_command()")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root)


def test_layer_contracts_hold(tmp_path):
    done = lint_imports(installed_layout(tmp_path))
    report = done.stdout + done.stderr
    assert "Contracts: " in report, report
    assert done.returncode == 0, report


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        result = lint_imports(installed_layout(Path(folder)))
        print(result.stdout + result.stderr)
        sys.exit(result.returncode)
