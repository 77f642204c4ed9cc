"""Start-up stays light: listing the commands and planning a batch import no heavy library."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("torch", "kornia", "cv2", "matplotlib", "roboticstoolbox", "mediapipe", "rerun", "ray")


@pytest.mark.parametrize("argv", [["--help"], ["batch", "--help"]])
def test_help_imports_no_heavy_module(argv):
    code = ("import sys\nfrom handtraj.tensorpipe.cli import main\n"
            f"code = main({argv!r})\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules), code)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[] 0"
