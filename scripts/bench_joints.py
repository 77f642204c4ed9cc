"""Per-joint accuracy of the lifted hands, and the palm orientation the lifting alone gives.

For each scene of ``scripts/bench_scenes.py`` and each lifting method, the session is processed
with the default settings and every lifted joint is scored against the exact truth:

- per joint: mean error (mm), its mean signed component along the camera ray (mm; positive:
  the lifted joint lies behind the true one, i.e. too far from the camera) and the mean error
  across the ray (mm), over the frames where the joint is valid;
- per evidence class (``keypoints3d.npz``'s ``source``): mean error and the mean ``joint_sigma_m``
  the lifting claims for those joints (mm), so claimed and actual uncertainty can be compared;
- palm orientation from the lifted joints alone, before any smoothing: per frame the rotation
  that best maps the true palm points (keypoints 0, 1, 5, 9, 13, 17) onto the lifted ones
  (Kabsch, centred), its angle in degrees (median, p95); next to it the output trajectory's
  orientation error (offset removed, as in bench_scenes), so the trajectory stage's share of the
  orientation error is visible.

    .venv/bin/python scripts/bench_joints.py --scenes traction leap-pinch
    .venv/bin/python scripts/bench_joints.py naive fit --scenes flap --per-joint
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scenes import SCENES, leap_folder, offset_removed_deg, scene_session, trajectory_at  # noqa: E402

from handtraj.kernels.hand_model import KEYPOINT_NAMES  # noqa: E402
from handtraj.tensorpipe.machine import describe_machine  # noqa: E402
from handtraj.tensorpipe.process import run_process  # noqa: E402

PALM = [0, 1, 5, 9, 13, 17]
EVIDENCE = {0: "none", 1: "measured", 2: "occluded", 3: "unmeasured", 4: "background"}


def kabsch_angle_deg(true_pts: np.ndarray, est_pts: np.ndarray) -> np.ndarray:
    """Angle (deg) of the best rotation taking centred ``true_pts`` onto ``est_pts``, per frame.

    Args:
        true_pts, est_pts: ``(T, P, 3)`` metres, finite.
    Returns:
        ``(T,)`` degrees.
    """
    a = true_pts - true_pts.mean(1, keepdims=True)
    b = est_pts - est_pts.mean(1, keepdims=True)
    u, _, vt = np.linalg.svd(np.einsum("tpi,tpj->tij", a, b))
    d = np.sign(np.linalg.det(u @ vt))
    s = np.ones((len(a), 3))
    s[:, 2] = d
    r = np.einsum("tij,tj,tjk->tik", u, s, vt).transpose(0, 2, 1)
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def score(result, npz: dict, truth: dict, positions: np.ndarray) -> dict:
    present = truth.get("present", np.ones(2, dtype=bool)).astype(bool)
    points = result.keypoints.points.double().numpy()
    true = truth["keypoints3d"][positions]
    valid = (result.keypoints.valid.numpy() & np.isfinite(points).all(-1) & np.isfinite(true).all(-1)
             & present[None, :, None])
    diff = np.nan_to_num(points - true)
    ray = np.nan_to_num(true / np.linalg.norm(true, axis=-1, keepdims=True))
    along = (diff * ray).sum(-1) * 1000.0
    across = np.linalg.norm(diff - (diff * ray).sum(-1, keepdims=True) * ray, axis=-1) * 1000.0
    error = np.linalg.norm(diff, axis=-1) * 1000.0
    out = {"joint": [], "evidence": {}}
    for j in range(21):
        m = valid[..., j]
        out["joint"].append((error[..., j][m].mean(), along[..., j][m].mean(), across[..., j][m].mean()) if m.any()
                            else (np.nan,) * 3)
    source = npz.get("source")
    sigma = npz.get("joint_sigma_m")
    if source is not None:
        for code, name in EVIDENCE.items():
            m = valid & (source == code)
            if m.any():
                claimed = float(np.nanmean(sigma[m]) * 1000.0) if sigma is not None else float("nan")
                out["evidence"][name] = (int(m.sum()), float(error[m].mean()), claimed)
    palm_deg, traj_deg = [], []
    times = truth["timestamps"][positions]
    for hand in np.flatnonzero(present):
        ok = valid[:, hand][:, PALM].all(-1)
        if ok.any():
            palm_deg.append(kabsch_angle_deg(true[ok, hand][:, PALM], points[ok, hand][:, PALM]))
        p, r, ok_t = trajectory_at(result.trajectories, times, hand)
        palm = truth["palm_rotation"][positions][:, hand]
        traj_deg.append(offset_removed_deg(palm[ok_t], r[ok_t]))
    palm_deg = np.concatenate(palm_deg) if palm_deg else np.zeros(0)
    traj_deg = np.concatenate(traj_deg) if traj_deg else np.zeros(0)
    out["palm"] = (float(np.median(palm_deg)), float(np.percentile(palm_deg, 95))) if palm_deg.size else (np.nan,) * 2
    out["traj"] = (float(np.median(traj_deg)), float(np.percentile(traj_deg, 95))) if traj_deg.size else (np.nan,) * 2
    out["all"] = float(error[valid].mean())
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("methods", nargs="*", default=["naive", "fit"])
    parser.add_argument("--scenes", nargs="+", default=["traction", "flap", "periodic-1.5m", "leap-pinch"],
                        choices=SCENES)
    parser.add_argument("--duration", type=float, default=8.0)
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_scenes"))
    parser.add_argument("--per-joint", action="store_true", help="print the per-joint table")
    args = parser.parse_args(argv)
    print(f"machine: {describe_machine()}")
    for scene in args.scenes:
        name = scene if scene.startswith("leap-") else f"{scene}_{args.duration:g}s"
        session = scene_session(scene, args.work / "scenes" / name, args.duration, leap_folder())
        truth = dict(np.load(session / "ground_truth" / "truth.npz"))
        for method in args.methods:
            out = args.work / "out_joints" / f"{session.name}_{method}"
            tick = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = run_process(session, out, keypoints=session / "openpose_json", lifting=method, force=True)
            seconds = time.perf_counter() - tick
            npz = dict(np.load(out / "keypoints3d.npz"))
            s = score(result, npz, truth, np.asarray(result.positions))
            print(f"\n## {scene} / {method}: all joints {s['all']:.1f} mm; palm from joints median "
                  f"{s['palm'][0]:.1f} p95 {s['palm'][1]:.1f} deg; trajectory median {s['traj'][0]:.1f} "
                  f"p95 {s['traj'][1]:.1f} deg; {seconds:.1f} s")
            for name_, (count, err, claimed) in s["evidence"].items():
                print(f"   evidence {name_:>10}: n={count:6d}  error {err:6.1f} mm  claimed sigma {claimed:6.1f} mm")
            if args.per_joint:
                print("   joint            error  along-ray  across")
                for j, (e, a, c) in enumerate(s["joint"]):
                    print(f"   {j:2d} {KEYPOINT_NAMES[j]:<14} {e:6.1f} {a:+9.1f} {c:7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
