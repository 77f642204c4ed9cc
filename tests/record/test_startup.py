"""`tensorpipe check` and `process --help` start without torch or kornia (session.py's camera is plain data,
kernels/intrinsics.py); the projection kernels import them only where a stage computes with them."""

from __future__ import annotations

import subprocess
import sys

from .helpers import make_session

TENSOR_MODULES = ("torch", "kornia")


def test_check_imports_neither_torch_nor_kornia(tmp_path):
    session = make_session(tmp_path / "session")
    code = ("import sys\nfrom handtraj.tensorpipe.cli import main\n"
            f"code = main(['check', {str(session)!r}])\n"
            f"print(sorted(m for m in {TENSOR_MODULES!r} if m in sys.modules), code)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.stdout.strip().splitlines()[-1] == "[] 0", done.stdout + done.stderr


def test_camera_module_reexports_the_plain_intrinsics():
    from handtraj.kernels import camera, intrinsics

    assert camera.PinholeCamera is intrinsics.PinholeCamera
    cam = intrinsics.PinholeCamera.thesis_kinect_v2()
    assert cam.matrix().dtype.is_floating_point and cam.matrix()[0, 0].item() == cam.fx


def test_process_help_imports_no_tensor_module():
    code = ("import sys\nfrom handtraj.tensorpipe.cli import main\n"
            "code = main(['process', '--help'])\n"
            f"print(sorted(m for m in {TENSOR_MODULES + ('scipy',)!r} if m in sys.modules), code)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.stdout.strip().splitlines()[-1] == "[] 0", done.stdout + done.stderr
