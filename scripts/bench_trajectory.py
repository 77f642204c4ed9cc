"""The trajectory stage against the truth: does the filter keep the real motion, and whose error is it?

For every scene (:data:`SCENES`, simulated at nominal noise; with ``--leap`` also the real Leap
Motion recordings in ``../shared/data/leap-recordings``: the real motion, depth rendered by the
simulator, the sensor's own palm orientation as a second truth) the trajectory stage
(:func:`trajectories_from_keypoints`) is fed three kinds of 3D joints (``--inputs``):

- ``lifted``: the joints ``tensorpipe process`` lifts from the simulated session (default settings),
  with the lifting's own per-joint ``sigma_m`` and sources, as the pipeline passes them;
- ``true+iso``: the simulator's exact joints plus white isotropic noise of ``--iso-sigma-mm``;
- ``true+tof``: the exact joints plus white noise elongated along the camera ray like a ToF camera's
  (``--tof-lateral-mm`` across, ``--tof-ray-mm`` along), given to the stage as the isotropic
  sigma of the same mean variance (the stage's noise model is isotropic per joint).

The truth inputs separate the trajectory stage's own error from the lifting's: on them every error
left is the stage's. Each configuration of :data:`VARIANTS` runs on each input; all is compared at
the camera's frame times:

- position: output (interpolated from 100 Hz) against the true position point, and the per-frame
  error of the same point in the input; ratio = output / per-frame (target <= 0.8);
- orientation (median / p95 deg, targets 5 / 15): ``rot`` against the same kind of hand frame
  built on the exact joints (the palm frame of a template of the true palm points, or the triple
  of the true keypoints); ``-off`` the same with one constant rotation between the two frames
  removed per hand and session (``R_out ~ R_true C``: a template built from biased joints turns
  the whole frame once); for the Leap recordings ``sensor``: against the sensor's palm frame
  (its axes are not ours: x distal, z palmar), constant offset removed per hand and session;
- lag: the time shift that best aligns the output position with the truth (target <= 50 ms causal);
- step: the largest step between consecutive 100 Hz output samples (deg), beside the truth's;
- checks (last lines): per variant and input over all scenes, the largest |lag| (lags at the
  search window's 300 ms end are listed apart: no shift in the window fits, e.g. a lifted input
  whose error is mostly carried from frame to frame) and every scene with a flipped frame (a step
  over 30 deg while the truth's largest is below 30);
- z pos / z rot: how honest the stage's per-frame measurement sigmas are (the lifting's
  ``joint_sigma_m`` for the position point, the palm fit's rotation sigma): the per-frame error over
  its sigma per axis, as a robust RMS (median of the chi-square-3 statistic over its median 0.79,
  square-rooted); 1 = calibrated, above 1 = the sigma claims too much accuracy.

Nothing here was tuned to these scenes; the noise of the truth inputs is the reader's choice.

    .venv/bin/python scripts/bench_trajectory.py [--duration 8] [--scenes periodic,flap] [--leap]
        [--inputs lifted,true+iso,true+tof] [--variants rts,thesis]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from handtraj.kernels.orientation import frames_from_keypoints
from handtraj.kernels.palm import PALM_KEYPOINTS, PALMAR_SIGN, estimate_palm_template, fit_palm, palm_axes, palmar_sign
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.machine import describe_machine
from handtraj.tensorpipe.process import run_process, trajectories_from_keypoints
from handtraj.tensorpipe.simulate import load_simulation_config, simulate_session

#: ../shared/data beside the checkout, as the tests find it; HANDTRAJ_SHARED_DATA overrides
LEAP_DIR = Path(os.environ.get("HANDTRAJ_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")) / "leap-recordings"

#: name -> configs/simulate.yaml overrides (nominal noise)
SCENES = {
    "traction": {"motion": "traction"},
    "periodic": {"motion": "periodic"},
    "torsion": {"motion": "torsion"},
    "periodic_2hz": {"motion": "periodic", "motions": {"periodic_period_s": 0.5, "periodic_amplitude_m": 0.04,
                                                        "periodic_depth_amplitude_m": 0.02}},
    "torsion_1.5hz": {"motion": "torsion", "motions": {"torsion_period_s": 0.67, "torsion_amplitude_deg": 30.0}},
    "flap": {"motion": "flap"},
    "grab": {"motion": "grab"},
}
#: name -> processing overrides of the trajectory stage
VARIANTS = {
    "rts": {},
    "rts causal": {"filter": {"zero_phase": False}},
    "rts ca": {"filter": {"model": "ca"}},
    "rts given-noise": {"filter": {"noise_search": 1.0}},  # the lifting's sigma as given (no noise search)
    "rts no-line-test": {"filter": {"line_test_p": 0.0}},  # the most likely pair, its residuals not tested
    "one-euro": {"filter": {"method": "one-euro"}},
    "butterworth": {"filter": {"method": "butterworth"}},
    "thesis": "thesis",  # the preset: causal Butterworth 1 Hz, triple (0, 9, 12)
    "none": {"filter": {"method": "none"}},
}
INPUTS = ("lifted", "true+iso", "true+tof")


@dataclass
class Joints:
    """What the trajectory stage is fed: ``(F, 2, 21, 3)`` metres, valid, sigma ``(F, 2, 21)`` m, source."""

    points: torch.Tensor
    valid: torch.Tensor
    sigma: torch.Tensor | None
    source: torch.Tensor | None


@dataclass
class Truth:
    """At the input's frame times: exact joints ``(F, 2, 21, 3)``, which hands move / exist, and the
    sensor's palm frame ``(F, 2, 3, 3)`` where the scene has one independent of the joints (Leap)."""

    points: np.ndarray
    moving: np.ndarray
    present: np.ndarray
    sensor_rotation: np.ndarray | None
    steps_deg: float


def deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def noisy_truth(points: np.ndarray, present: np.ndarray, kind: str, args, rng: np.random.Generator) -> Joints:
    """The exact joints plus white noise of a known size (module notes)."""
    valid = np.isfinite(points).all(-1) & present[None, :, None]
    if kind == "true+iso":
        sigma = args.iso_sigma_mm * 1e-3
        noise = rng.normal(0.0, sigma, points.shape)
    else:
        lateral, ray = args.tof_lateral_mm * 1e-3, args.tof_ray_mm * 1e-3
        direction = points / np.linalg.norm(points, axis=-1, keepdims=True)  # camera at the origin
        noise = rng.normal(0.0, lateral, points.shape)
        along = (noise * direction).sum(-1, keepdims=True)
        noise = noise - along * direction + direction * rng.normal(0.0, ray, points.shape[:-1] + (1,))
        sigma = float(np.sqrt((2 * lateral ** 2 + ray ** 2) / 3))
    p = torch.from_numpy(np.where(valid[..., None], points + noise, np.nan))
    v = torch.from_numpy(valid)
    return Joints(p, v, torch.where(v, sigma, float("nan")).double(), None)


def true_frames(points: np.ndarray, method: str, triple) -> np.ndarray:
    """``(F, 2, 3, 3)`` the exact hand frame of the true joints (palm template of the truth itself)."""
    p = torch.from_numpy(points).movedim(0, 1)  # (2, F, 21, 3)
    if method == "triple":
        R, _ = frames_from_keypoints(p, tuple(triple))
        return R.movedim(0, 1).numpy()
    palm = p[:, :, list(PALM_KEYPOINTS)]
    ok = torch.isfinite(palm).all(-1)
    template, _ = estimate_palm_template(palm, ok)
    valid = torch.isfinite(p).all(-1)
    sign = palmar_sign(p, valid, torch.tensor(PALMAR_SIGN, dtype=p.dtype))
    axes, _ = palm_axes(template, sign)
    var = torch.where(ok, 1e-6, float("inf")).to(p.dtype)
    R, _, _, _ = fit_palm(palm, var, template.unsqueeze(1), axes.unsqueeze(1))
    return R.movedim(0, 1).numpy()


def at_times(out, t_query: np.ndarray, hand: int, shift: float = 0.0):
    """Output position / rotation of one hand at ``t_query + shift`` (linear / slerp from 100 Hz)."""
    t = out.t.double().numpy()
    valid = out.valid[:, hand].numpy()
    tq = t_query + shift
    inside = (tq >= t[0]) & (tq <= t[-1])
    index = np.clip(np.searchsorted(t, tq), 1, len(t) - 1)
    ok = inside & valid[index] & valid[index - 1]
    position = np.full((len(tq), 3), np.nan)
    rotation = np.full((len(tq), 3, 3), np.nan)
    if valid.sum() > 1:
        position = np.stack([np.interp(tq, t[valid], out.position[valid, hand, k].double().numpy()) for k in range(3)], -1)
        slerp = Slerp(t[valid], Rotation.from_quat(out.quaternion[valid, hand].double().numpy()[:, [1, 2, 3, 0]]))
        rotation[ok] = slerp(tq[ok]).as_matrix()
    return position, rotation, ok


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = (np.einsum("nij,nij->n", a, b) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def constant_offset(R_out: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """The one body-frame rotation ``C`` with ``R_out ~ R_true C`` (chordal least squares), ``(3, 3)``."""
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", R_true, R_out))
    return U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt


def offset_removed(R_out: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Angles after removing the one constant body-frame offset (:func:`constant_offset`);
    ``(n, 3, 3)`` each -> ``(n,)`` degrees."""
    return angle_deg(R_out @ constant_offset(R_out, R_true).T, R_true)


#: the sensor's palm axes (x distal, y, z palmar) as ours (x = y x z, y palmar, z distal): ours = sensor @ this
SENSOR_TO_PALM_AXES = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def convention_report(true_points: np.ndarray, sensor: np.ndarray, present: np.ndarray) -> str:
    """Is the sensor's palm frame ours up to a constant? Our palm frame built on the exact joints
    against the sensor's, per hand: the offset's angle from the nominal axis permutation and what
    is left once that one constant is removed (median / p95 deg)."""
    ours = true_frames(true_points, "palm", (0, 9, 12))
    parts = []
    for hand in np.flatnonzero(present):
        ok = np.isfinite(ours[:, hand]).all((-1, -2)) & np.isfinite(sensor[:, hand]).all((-1, -2))
        offset = constant_offset(ours[ok, hand], sensor[ok, hand])
        beyond = angle_deg(offset[None], SENSOR_TO_PALM_AXES[None])[0]
        left = offset_removed(ours[ok, hand], sensor[ok, hand])
        parts.append(f"{('left', 'right')[hand]}: constant offset {beyond:.1f} deg beyond the axis permutation, "
                     f"then {np.median(left):.1f} / {np.percentile(left, 95):.1f} deg")
    return "  our palm frame on the exact joints vs the sensor's: " + "; ".join(parts)


def best_lag_s(out, t: np.ndarray, truth_p: np.ndarray, hand: int, frames_ok: np.ndarray) -> float:
    """Shift of the output (s) that minimises its mean position error (output lags by that much)."""
    shifts = np.arange(-0.05, 0.3001, 0.002)
    errors = []
    for s in shifts:
        p, _, ok = at_times(out, t, hand, s)
        ok = ok & frames_ok
        errors.append(np.nanmean(np.linalg.norm(p[ok] - truth_p[ok], axis=-1)) if ok.any() else np.inf)
    return float(shifts[int(np.argmin(errors))])


def evaluate(name: str, variant, joints: Joints, t: np.ndarray, truth: Truth, rate: float) -> dict:
    cfg = load_processing_config(preset=variant) if isinstance(variant, str) else load_processing_config(overrides=variant)
    tick = time.perf_counter()
    stages = trajectories_from_keypoints(joints.points, joints.valid, t, cfg, rate, source=joints.source,
                                         joint_sigma_m=joints.sigma)
    seconds = time.perf_counter() - tick
    out = stages.output
    k = cfg.trajectory.position_keypoint
    frame_truth = true_frames(truth.points, cfg.trajectory.orientation_method, cfg.trajectory.orientation_keypoints)
    points = joints.points.double().numpy()
    row = {"variant": name, "seconds": seconds, "frame": cfg.trajectory.orientation_method}
    errs = {key: [] for key in ("out", "raw", "rot", "off", "sensor", "lag", "step", "z_pos", "z_rot")}
    raw_p, raw_R = stages.raw_position.double().numpy(), stages.raw_rotation.double().numpy()
    sig_p, sig_R = stages.raw_position_sigma.double().numpy(), stages.raw_rotation_sigma.double().numpy()
    for hand in (0, 1):
        if not truth.present[hand]:
            continue
        true_p = truth.points[:, hand, k]
        raw = np.linalg.norm(points[:, hand, k] - true_p, axis=-1)
        errs["raw"].append(raw[np.isfinite(raw)])
        # calibration of the stage's per-frame measurement sigmas: error / sigma per axis (1 = honest)
        use = stages.raw_valid[:, hand].numpy() & np.isfinite(sig_p[:, hand]) & np.isfinite(sig_R[:, hand])
        use &= np.isfinite(frame_truth[:, hand]).all((-1, -2))
        errs["z_pos"].append(((raw_p[use, hand] - true_p[use]) ** 2).sum(-1) / (3 * sig_p[use, hand] ** 2))
        errs["z_rot"].append(np.radians(angle_deg(raw_R[use, hand], frame_truth[use, hand])) ** 2 / (3 * sig_R[use, hand] ** 2))
        p, R, ok = at_times(out, t, hand)
        ok = ok & np.isfinite(frame_truth[:, hand]).all((-1, -2))
        errs["out"].append(np.linalg.norm(p[ok] - true_p[ok], axis=-1))
        errs["rot"].append(angle_deg(R[ok], frame_truth[ok, hand]))
        if ok.sum() > 2:
            errs["off"].append(offset_removed(R[ok], frame_truth[ok, hand]))
            if truth.sensor_rotation is not None:
                errs["sensor"].append(offset_removed(R[ok], truth.sensor_rotation[ok, hand]))
        if truth.moving[hand]:
            errs["lag"].append(best_lag_s(out, t, true_p, hand, ok))
        q = out.rotation[:, hand].double().numpy()
        both = out.valid[1:, hand].numpy() & out.valid[:-1, hand].numpy()
        errs["step"].append(angle_deg(q[1:][both], q[:-1][both]))
    cat = np.concatenate
    stat = lambda key, f: float(f(cat(errs[key]))) if errs[key] and cat(errs[key]).size else float("nan")  # noqa: E731
    row.update(
        position_mm=1000 * stat("out", np.mean), per_frame_mm=1000 * stat("raw", np.mean),
        rot_median=stat("rot", np.median), rot_p95=stat("rot", lambda e: np.percentile(e, 95)),
        off_median=stat("off", np.median), off_p95=stat("off", lambda e: np.percentile(e, 95)),
        sensor_median=stat("sensor", np.median), sensor_p95=stat("sensor", lambda e: np.percentile(e, 95)),
        lag_ms=1000 * float(np.mean(errs["lag"])) if errs["lag"] else float("nan"),
        max_step_deg=float(max((s.max() for s in errs["step"] if s.size), default=float("nan"))),
        z_pos=float(np.sqrt(stat("z_pos", np.median) / 0.79)), z_rot=float(np.sqrt(stat("z_rot", np.median) / 0.79)),
    )
    row["ratio"] = row["position_mm"] / row["per_frame_mm"]
    return row


def joint_sigma_report(joints: Joints, true_points: np.ndarray) -> str:
    """Per palm joint: the lifted joints' error against the truth beside the sigma the lifting
    claims for them, robustly (the errors have heavy tails): median 3D error / (median claimed
    sigma x 1.54, the median 3D error of an honest isotropic sigma), the p95 3D error (mm), and
    the median error along the camera ray (mm)."""
    p = joints.points.double().numpy()
    ok = joints.valid.numpy() & np.isfinite(p).all(-1) & np.isfinite(true_points).all(-1)  # a hand the scene lacks: none
    sigma = joints.sigma.double().numpy() if joints.sigma is not None else np.full(ok.shape, np.nan)
    parts = []
    for j in PALM_KEYPOINTS:
        e = (p[..., j, :] - true_points[..., j, :])[ok[..., j]]
        if not e.size:
            continue
        ray = true_points[..., j, :][ok[..., j]]
        ray = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
        norm = np.linalg.norm(e, axis=-1)
        honest = 1.538 * np.nanmedian(sigma[..., j][ok[..., j]])
        parts.append(f"{j}: {np.median(norm) / honest:.1f}x, p95 {1000 * np.percentile(norm, 95):.0f}, "
                     f"ray {1000 * np.median(np.abs((e * ray).sum(-1))):.0f}")
    return ("  lifted palm joints: median error / claimed sigma's, p95 error mm, median |error along the ray| mm: "
            + "; ".join(parts))


def truth_steps(truth: dict, rate_out: float = 100.0) -> float:
    """The truth's own largest step between 100 Hz samples (from the 60 Hz Vicon rotation)."""
    times, R = truth["vicon_times"], truth["vicon_rotation"]
    grid = np.arange(times[0], times[-1], 1 / rate_out)
    worst = 0.0
    for hand in (0, 1):
        if not np.isfinite(R[:, hand]).all():
            continue
        r = Slerp(times, Rotation.from_matrix(R[:, hand]))(grid).as_matrix()
        worst = max(worst, float(angle_deg(r[1:], r[:-1]).max()))
    return worst


def scene_sessions(args, work: Path):
    """(name, session folder, truth.npz dict) for every simulated scene and Leap recording asked for."""
    base = {"hands": 2, "duration_s": args.duration, "seed": args.seed}
    for scene in [s for s in args.scenes.split(",") if s]:
        session = work / scene
        sim = simulate_session(session, load_simulation_config(overrides=deep_merge(base, SCENES[scene])))
        yield scene, session, dict(np.load(sim.truth)), False
    if args.leap:
        recordings = sorted(Path(args.leap_dir).glob("*.json*"))
        if not recordings:
            raise SystemExit(f"--leap: no recordings (*.json, *.json.lz) in {args.leap_dir}; set --leap-dir or HANDTRAJ_SHARED_DATA")
        for path in recordings:
            session = work / path.name.split(".")[0]
            sim = simulate_session(session, load_simulation_config(overrides={"seed": args.seed}), leap=path)
            yield "leap:" + path.name.split(".")[0], session, dict(np.load(sim.truth)), True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=8.0, help="seconds per simulated scene")
    parser.add_argument("--scenes", default=",".join(SCENES), help=f"comma-separated, from {list(SCENES)}; '' for none")
    parser.add_argument("--leap", action="store_true", help="also the real Leap Motion recordings (--leap-dir)")
    parser.add_argument("--leap-dir", default=str(LEAP_DIR))
    parser.add_argument("--inputs", default=",".join(INPUTS), help=f"comma-separated, from {list(INPUTS)}")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {list(VARIANTS)}")
    parser.add_argument("--iso-sigma-mm", type=float, default=5.0)
    parser.add_argument("--tof-lateral-mm", type=float, default=3.0)
    parser.add_argument("--tof-ray-mm", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    inputs = args.inputs.split(",")
    variants = {name: VARIANTS[name] for name in args.variants.split(",")}
    print(describe_machine())
    print(f"scenes {args.scenes or '-'}{' + leap recordings' if args.leap else ''}, {args.duration:g} s each, nominal "
          f"noise, seed {args.seed}; inputs {inputs} (iso {args.iso_sigma_mm:g} mm; tof {args.tof_lateral_mm:g} mm "
          f"across / {args.tof_ray_mm:g} mm along the ray); times on a shared CPU")
    head = (f"{'scene':22s} {'input':9s} {'variant':11s} {'frame':6s} {'pos mm':>6s} {'in mm':>6s} {'ratio':>5s} "
            f"{'rot med':>7s} {'p95':>5s} {'-off med':>8s} {'p95':>5s} {'sensor':>6s} {'p95':>5s} {'lag ms':>6s} "
            f"{'step':>5s} {'z pos':>5s} {'z rot':>5s} {'s':>4s}")
    results = []  # (scene, input, variant, row, truth's largest step) for the closing checks
    with tempfile.TemporaryDirectory() as work:
        for scene, session, truth_npz, is_leap in scene_sessions(args, Path(work)):
            rng = np.random.default_rng(args.seed)
            present = np.asarray(truth_npz["present"], dtype=bool)
            moving = np.asarray(truth_npz["moving"], dtype=bool) & present
            lifted_run = run_process(session, None, keypoints=session / "openpose_json") if "lifted" in inputs else None
            rate = (lifted_run.metadata["clock"]["resample_rate_hz"] if lifted_run is not None
                    else load_simulation_config().timing.device_rate_hz)
            print(f"\n{scene}: {len(truth_npz['timestamps'])} frames; truth's largest 100 Hz step "
                  f"{truth_steps(truth_npz):.1f} deg\n{head}")
            if is_leap:
                rows = truth_npz["positions"]
                print(convention_report(truth_npz["keypoints3d"][rows], truth_npz["palm_rotation"][rows], present))
            for kind in inputs:
                if kind == "lifted":
                    lifted = lifted_run.keypoints
                    t, rows = lifted_run.timestamps, lifted_run.positions
                    joints = Joints(lifted.points, lifted.valid, lifted.sigma_m, lifted.source)
                    print(joint_sigma_report(joints, truth_npz["keypoints3d"][rows]))
                else:
                    t, rows = truth_npz["timestamps"], truth_npz["positions"]
                    joints = noisy_truth(truth_npz["keypoints3d"][rows], present, kind, args, rng)
                sensor = truth_npz["palm_rotation"][rows] if is_leap else None
                truth = Truth(truth_npz["keypoints3d"][rows], moving, present, sensor, 0.0)
                for name, variant in variants.items():
                    r = evaluate(name, variant, joints, t, truth, rate)
                    print(f"{scene:22s} {kind:9s} {name:11s} {r['frame']:6s} {r['position_mm']:6.1f} {r['per_frame_mm']:6.1f} "
                          f"{r['ratio']:5.2f} {r['rot_median']:7.1f} {r['rot_p95']:5.1f} {r['off_median']:8.1f} "
                          f"{r['off_p95']:5.1f} {r['sensor_median']:6.1f} {r['sensor_p95']:5.1f} {r['lag_ms']:6.0f} "
                          f"{r['max_step_deg']:5.1f} {r['z_pos']:5.2f} {r['z_rot']:5.2f} {r['seconds']:4.1f}", flush=True)
                    results.append((scene, kind, name, r, truth_steps(truth_npz)))
    print_checks(results)


#: the lag search's window (best_lag_s): a lag at its end is no measurement
LAG_WINDOW_S = (-0.05, 0.3)
#: the no-flipped-frame rule: no step over this between 100 Hz samples unless the truth turns that fast
FLIP_DEG = 30.0


def print_checks(results: list) -> None:
    """The targets on lag and flipped frames, per variant and input, over all scenes: the largest
    |lag| (ms; lags at the search window's end are listed apart: the shift found nothing there) and
    every scene whose output steps more than FLIP_DEG between 100 Hz samples while the truth does not."""
    print(f"\nchecks: causal lag target <= 50 ms; no step > {FLIP_DEG:g} deg between 100 Hz samples "
          "unless the truth's is")
    for name in dict.fromkeys(r[2] for r in results):
        for kind in dict.fromkeys(r[1] for r in results):
            rows = [r for r in results if r[2] == name and r[1] == kind]
            lags = [(scene, r["lag_ms"]) for scene, _, _, r, _ in rows if np.isfinite(r["lag_ms"])]
            at_end = [scene for scene, lag in lags if lag >= 1000 * LAG_WINDOW_S[1] - 5]
            inside = [(scene, lag) for scene, lag in lags if scene not in at_end]
            worst = max(inside, key=lambda x: abs(x[1])) if inside else ("-", float("nan"))
            flips = [f"{scene} {r['max_step_deg']:.1f} (truth {truth:.1f})" for scene, _, _, r, truth in rows
                     if r["max_step_deg"] > FLIP_DEG and truth <= FLIP_DEG]
            steps = max(((r["max_step_deg"], scene) for scene, _, _, r, _ in rows), default=(float("nan"), "-"))
            print(f"  {name:16s} {kind:9s} |lag| max {abs(worst[1]):4.0f} ms ({worst[0]})"
                  f"{'; at the window end: ' + ', '.join(at_end) if at_end else ''}; largest step {steps[0]:.1f} deg "
                  f"({steps[1]}); flipped: {', '.join(flips) if flips else 'none'}")


if __name__ == "__main__":
    main()
