"""Where the palm orientation's error on lifted joints comes from, and what another palm fit would change.

For the scenes of ``scripts/bench_trajectory.py`` (simulated at nominal noise, seed ``--seeds``;
with ``--leap`` the real Leap Motion recordings, the sensor's own palm frame as a second truth)
the joints ``tensorpipe process`` lifts (default settings, ``fit``) are compared with the exact ones:

1. **Per palm point** (0, 1, 5, 9, 13, 17), pooled over the simulated scenes and over the Leap
   recordings: the 3D error (median, mm) and its parts along the camera ray and across it; the
   *template shape* error (the session's lifted palm template against the template of the exact
   joints, aligned: a constant per session, it turns the frame once); the *own residual* (each
   frame's lifted palm against its own template after weighted Kabsch: what a palm fit can see
   and reweigh, rms per axis along the ray | across); the *non-rigid* error (each frame's lifted
   palm against the exact palm after aligning the two: what the palm fit cannot recover by
   rotating); the sigma the lifting claims; each point's distance from the best plane of the
   wrist and the four MCPs in the lifted and the exact template; and the lifted template's wrist
   to point distance against the fit's own bone length (0 -> 1, 5, 9, 13, 17).
2. **Per scene, the per-frame palm fit's error** (filter ``none``): median / p95, the median
   rotation about the hand's across (x), palmar normal (y) and distal (z) axes, the share of
   frames over 30 deg, the lag-1 autocorrelation of the error (mean of three axes, consecutive
   frames), and Spearman's rank correlation of each frame's error with the rotation sigma the
   stage gives it and with the fit's mean 2D residual of the palm points (which the stage does
   not receive today); and the orientation PSD the default smoother's search chose per hand
   (rad^2/s^3; ``filter.psd_search`` grid around ``filter.angular_acceleration_psd``).
3. **Candidates, in the same run** (the stage with its palm fit replaced; rts = the default
   smoother, none = per frame): ``default``; ``equal`` weights; ``irls`` (Cauchy reweighting per
   frame, scale = each point's variance, c = 3, 5 rounds); ``session-scale`` (each palm point's
   variance scaled by its own median Kabsch residual over the session, 3 rounds); ``no-thumb``
   (point 1 left out); ``anisotropic`` (weighted Procrustes with each point's covariance
   elongated along its camera ray, the ray / across ratio per point from the session's own
   residuals, Gauss-Newton on SO(3)); ``flat-sigma`` (the lifting's sigma without its 2D-residual
   factor ``sqrt(1 + (residual_px / 2 px)^2)``, 2 px = ``fit.pixel_sigma_px``: the fit's sigma
   before it held its reprojection misfit, which this script's first run found to rank the
   orientation error and which the fit now applies); ``rigidity`` (each frame's rotation
   variance scaled by its palm's reduced chi-square over the session median, at least 1);
   ``rotation-gate`` (the rotation smoother with the positions' outlier gate, 16.3); and three
   oracles that need the truth: ``true-template`` (the exact palm's template fitted to the
   lifted points), ``true-points`` (the lifted template fitted to the exact points) and
   ``true-variance`` (each frame's variance its real squared error, a constant offset removed). Columns: rot med / p95, -off med / p95 (one
   constant rotation per hand removed), sensor med (Leap), largest 100 Hz step (deg).

Nothing is tuned to these scenes.

    .venv/bin/python scripts/bench_palm_sources.py [--duration 8] [--seeds 3] [--leap] [--scenes ...]
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

import bench_trajectory as bt
from handtraj.kernels.palm import (PALM_KEYPOINTS, PALMAR_SIGN, estimate_palm_template, fit_palm, palm_axes, palmar_sign,
                                   weighted_kabsch)
from handtraj.tensorpipe.config import load_processing_config
from handtraj.tensorpipe.machine import describe_machine
from handtraj.tensorpipe.process import run_process, trajectories_from_keypoints
from handtraj.tensorpipe.process import trajectory as stage

PALM = list(PALM_KEYPOINTS)
#: median of the chi-square distribution with 3 degrees of freedom
CHI3_MEDIAN = 2.366
#: the fit's 2D noise (``fit.pixel_sigma_px``, kernels.handfit.FitWeights), the scale of ``flat-sigma``
PIXEL_SIGMA_PX = load_processing_config().fit.pixel_sigma_px


def lifted_scenes(args, work: Path):
    """(name, dict of the lifted joints and the truth at their frames) per scene and recording."""
    for seed in args.seeds:
        args.seed = seed
        for scene, session, truth, is_leap in bt.scene_sessions(args, work / f"s{seed}"):
            run = run_process(session, None, keypoints=session / "openpose_json")
            k, rows = run.keypoints, run.positions
            yield f"{scene} s{seed}", dict(
                points=k.points.double(), valid=k.valid, sigma=k.sigma_m.double(), source=k.source,
                residual_px=k.residual_px.double(), bones=k.hand_bone_lengths.double(), t=np.asarray(run.timestamps),
                rate=run.metadata["clock"]["resample_rate_hz"], truth=truth["keypoints3d"][rows],
                present=np.asarray(truth["present"], bool), moving=np.asarray(truth["moving"], bool),
                sensor=truth["palm_rotation"][rows] if is_leap else None, leap=is_leap)


def hands(d):
    return [h for h in (0, 1) if d["present"][h] and bool(d["valid"][:, h][:, PALM].any())]


def _template(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return estimate_palm_template(points, valid)[0]


def _align(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``target`` less ``source`` carried onto it by weighted Kabsch (per frame), ``(*, 6, 3)``."""
    R, t, _ = weighted_kabsch(source, target, weights)
    return target - (source @ R.transpose(-1, -2) + t.unsqueeze(-2))


def out_of_plane(template: torch.Tensor) -> torch.Tensor:
    """``(6,)`` each template point's distance from the best plane of the wrist and the four MCPs (m)."""
    five = template[[0, 2, 3, 4, 5]]
    if not bool(torch.isfinite(five).all()):
        return torch.full((6,), float("nan"), dtype=template.dtype)
    centre = five.mean(0)
    normal = torch.linalg.svd(five - centre).Vh[-1]
    return (template - centre) @ normal


def point_table(data: dict) -> str:
    """Table 1 (module notes) as Markdown: per palm point and group (simulated / Leap)."""
    rows = {}
    for name, d in data.items():
        group = "Leap" if d["leap"] else "simulated"
        truth = torch.from_numpy(d["truth"]).double()
        for h in hands(d):
            p, v = d["points"][:, h][:, PALM], d["valid"][:, h][:, PALM] & torch.isfinite(d["points"][:, h][:, PALM]).all(-1)
            p = torch.where(v[..., None], p, float("nan"))
            q = truth[:, h][:, PALM]
            ray = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
            e = p - q
            along = (e * ray).sum(-1)
            template, true_template = _template(p, v), _template(q, torch.isfinite(q).all(-1))
            shape = (torch.linalg.vector_norm(_align(true_template, template, torch.ones(6, dtype=p.dtype)), dim=-1)
                     if bool(torch.isfinite(template).all()) else torch.full((6,), float("nan")))
            w = v.to(p.dtype)
            enough = v.sum(-1, keepdim=True) >= 5
            own = _align(template, p, w) if bool(torch.isfinite(template).all()) else torch.full_like(p, float("nan"))
            own_along = (own * ray).sum(-1)
            nonrigid = _align(q, p, w)
            flat_lifted, flat_true = out_of_plane(template), out_of_plane(true_template)
            # the template's wrist-to-point distances against the fit's bones 0 -> 1, 5, 9, 13, 17
            reach = torch.linalg.vector_norm(template - template[:1], dim=-1)
            bone = torch.cat((torch.zeros(1, dtype=p.dtype), d["bones"][h][PALM[1:]]))
            for k, j in enumerate(PALM):
                r = rows.setdefault((group, j), {key: [] for key in ("e", "ray", "across", "shape", "own_ray", "own_lat",
                                                                      "nonrigid", "sigma", "flat", "flat_true", "bone")})
                r["flat"].append(flat_lifted[k:k + 1].abs())
                r["flat_true"].append(flat_true[k:k + 1].abs())
                r["bone"].append((reach[k:k + 1] - bone[k:k + 1]).abs() if k else torch.full((1,), float("nan"), dtype=p.dtype))
                m = v[:, k]
                r["e"].append(torch.linalg.vector_norm(e[m, k], dim=-1))
                r["ray"].append(along[m, k].abs())
                r["across"].append(torch.linalg.vector_norm(e[m, k] - along[m, k, None] * ray[m, k], dim=-1))
                r["shape"].append(shape[k:k + 1])
                mm = m & enough[:, 0]
                r["own_ray"].append(own_along[mm, k] ** 2)
                r["own_lat"].append(((own[mm, k] - own_along[mm, k, None] * ray[mm, k]) ** 2).sum(-1))
                r["nonrigid"].append(torch.linalg.vector_norm(nonrigid[mm, k], dim=-1))
                r["sigma"].append(d["sigma"][:, h][:, PALM][m, k])
    lines = ["| group | point | error med mm | along ray | across | template shape | own residual ray \\| across (rms/axis) "
             "| non-rigid med | claimed sigma | off the MCP plane: template \\| exact | template - fit bone |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (group, j), r in rows.items():
        c = {key: torch.cat(val) for key, val in r.items()}
        med = lambda x: 1000 * float(torch.nanmedian(x)) if x.numel() else float("nan")  # noqa: E731
        # rms per axis, robustly: median of the squares over the median of chi-square 1 / 2
        own_ray = 1000 * float(torch.sqrt(torch.nanmedian(c["own_ray"]) / 0.455))
        own_lat = 1000 * float(torch.sqrt(torch.nanmedian(c["own_lat"]) / 1.386))
        lines.append(f"| {group} | {j} | {med(c['e']):.1f} | {med(c['ray']):.1f} | {med(c['across']):.1f} | "
                     f"{med(c['shape']):.1f} | {own_ray:.1f} \\| {own_lat:.1f} | {med(c['nonrigid']):.1f} | {med(c['sigma']):.1f} | "
                     f"{med(c['flat']):.1f} \\| {med(c['flat_true']):.1f} | {med(c['bone']):.1f} |")
    return "\n".join(lines)


def frame_errors(R: np.ndarray, R_true: np.ndarray):
    """Per frame: the angle (deg) and the error's rotation vector in the true hand axes (deg)."""
    from scipy.spatial.transform import Rotation
    ok = np.isfinite(R).all((-1, -2)) & np.isfinite(R_true).all((-1, -2))
    E = np.einsum("nji,njk->nik", R_true[ok], R[ok])
    return ok, np.degrees(Rotation.from_matrix(E).as_rotvec())


def stage_palm_fit(d: dict, h: int, variance: torch.Tensor | None = None):
    """The stage's per-frame palm fit of one hand: rotation ``(F, 3, 3)``, its sigma ``(F,)`` rad."""
    p = d["points"][:, h]
    v = d["valid"][:, h] & torch.isfinite(p).all(-1)
    p = torch.where(v[..., None], p, float("nan"))
    if variance is None:
        sigma = d["sigma"][:, h]
        variance = torch.where(v & torch.isfinite(sigma) & (sigma > 0), sigma ** 2, torch.where(v, 1e-4, float("inf")))
    template, _ = estimate_palm_template(p[:, PALM], v[:, PALM])
    sign = palmar_sign(p, v, torch.tensor(PALMAR_SIGN[h], dtype=p.dtype))
    axes, _ = palm_axes(template, sign)
    R, _, var, _ = fit_palm(p[:, PALM], variance[:, PALM], template, axes)
    return R.numpy(), np.sqrt(var.numpy())


def frame_table(data: dict) -> str:
    """Table 2 (module notes) as Markdown, one row per scene."""
    lines = ["| scene | per-frame rot med / p95 | about across / normal / distal (med deg) | > 30 deg | lag-1 autocorr "
             "| Spearman with stage sigma | with fit 2D residual | rts orientation PSD |", "|---|---|---|---|---|---|---|---|"]
    for name, d in data.items():
        R_true = bt.true_frames(d["truth"], "palm", (0, 9, 12))
        stages = trajectories_from_keypoints(d["points"], d["valid"], d["t"], None, d["rate"], source=d["source"],
                                             joint_sigma_m=d["sigma"])
        psd = " / ".join(f"{stages.filter_psd['orientation'][h]:.0f}" for h in hands(d))
        ang, axes, ac, rho_s, rho_px = [], [], [], [], []
        for h in hands(d):
            R, sigma = stage_palm_fit(d, h)
            ok, rv = frame_errors(R, R_true[:, h])
            if ok.sum() < 10:
                continue
            a = np.linalg.norm(rv, axis=-1)
            ang.append(a)
            axes.append(np.abs(rv))
            idx = np.flatnonzero(ok)
            step = np.flatnonzero(np.diff(idx) == 1)
            ac.append(np.nanmean([np.corrcoef(rv[step, k], rv[step + 1, k])[0, 1] for k in range(3)]))
            rho_s.append(spearmanr(a, sigma[ok])[0])
            px = np.nanmean(d["residual_px"][:, h][:, PALM].numpy(), -1)[ok]
            rho_px.append(spearmanr(a, px, nan_policy="omit")[0])
        if not ang:
            lines.append(f"| {name} | no palm template | | | | | | {psd} |")
            continue
        a, x = np.concatenate(ang), np.concatenate(axes)
        lines.append(f"| {name} | {np.median(a):.1f} / {np.percentile(a, 95):.1f} | "
                     f"{np.median(x[:, 0]):.1f} / {np.median(x[:, 1]):.1f} / {np.median(x[:, 2]):.1f} | "
                     f"{100 * np.mean(a > 30):.0f} % | {np.mean(ac):.2f} | {np.mean(rho_s):.2f} | {np.mean(rho_px):.2f} | {psd} |")
    return "\n".join(lines)


# ------------------------------------------------------------------ candidates (the stage's fit_palm replaced)
def _weights(variance: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    ok = torch.isfinite(points).all(-1) & torch.isfinite(variance) & (variance > 0)
    return ok, torch.where(ok, 1.0 / torch.where(ok, variance, 1.0), 0.0)


def _residual_sq(template, points, weights):
    R, t, ok = weighted_kabsch(template, points, weights)
    fitted = template @ R.transpose(-1, -2) + t.unsqueeze(-2)
    return ((fitted - torch.nan_to_num(points)) ** 2).sum(-1), ok


def irls_fit(c: float = 3.0, rounds: int = 5):
    """Cauchy-reweighted Kabsch per frame: ``w = w0 / (1 + z^2 / c^2)``, z the point's residual in its sigmas."""
    def fit(points, variance, template, axes):
        ok, w0 = _weights(variance, points)
        w = w0
        for _ in range(rounds):
            r2, _ = _residual_sq(template, points, w)
            w = w0 / (1 + torch.nan_to_num(r2 * w0) / c ** 2)
        return fit_palm(points, torch.where(w > 0, 1.0 / torch.where(w > 0, w, 1.0), float("inf")), template, axes)
    return fit


def session_scale_fit(rounds: int = 3):
    """Each palm point's variance times the session median of its squared Kabsch residual in its
    sigmas over the chi-square-3 median (dof-corrected), re-estimated ``rounds`` times."""
    def fit(points, variance, template, axes):
        ok, _ = _weights(variance, points)
        scale = torch.ones(points.shape[:-3] + (1, points.shape[-2]), dtype=points.dtype, device=points.device)
        K = ok.sum(-1, keepdim=True).to(points.dtype)
        for _ in range(rounds):
            _, w = _weights(variance * scale, points)
            r2, fit_ok = _residual_sq(template, points, w)
            z2 = torch.where(ok & fit_ok.unsqueeze(-1), r2 / torch.where(ok, variance, 1.0) / ((3 * K - 6) / (3 * K)).clamp_min(0.1),
                             float("nan"))
            scale = torch.nan_to_num(torch.nanmedian(z2, dim=-2, keepdim=True).values / CHI3_MEDIAN, nan=1.0).clamp_min(1e-4)
        return fit_palm(points, variance * scale, template, axes)
    return fit


def rigidity_fit(points, variance, template, axes):
    """The rotation variance scaled up where the frame's palm is less rigid than the session's
    usual: by its reduced chi-square of the Kabsch fit over the session median (at least 1)."""
    rotation, centre, var, ok = fit_palm(points, variance, template, axes)
    seen, w = _weights(variance, points)
    r2, _ = _residual_sq(template, points, w)
    reduced = torch.where(ok, (torch.nan_to_num(r2) * w).sum(-1) / (3 * seen.sum(-1) - 6).clamp_min(1), float("nan"))
    scale = (reduced / torch.nanmedian(reduced, dim=-1, keepdim=True).values).clamp_min(1.0)
    return rotation, centre, var * torch.nan_to_num(scale, nan=1.0), ok


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``(*, 3)`` -> ``(*, 3, 3)`` with ``skew(v) @ u = v x u``."""
    zero = torch.zeros_like(v[..., 0])
    return torch.stack((torch.stack((zero, -v[..., 2], v[..., 1]), -1), torch.stack((v[..., 2], zero, -v[..., 0]), -1),
                        torch.stack((-v[..., 1], v[..., 0], zero), -1)), -2)


def anisotropic_fit(rounds: int = 3, steps: int = 6):
    """Weighted Procrustes with each point's covariance elongated along its camera ray: ``sum_j
    e_j^T W_j e_j``, ``e_j = R s_j + t - p_j``, ``W_j = (I - r r^T) / (v_j a_lat) + r r^T / (v_j
    a_ray)``, ``r`` the point's ray (camera at the origin), ``v_j`` its variance; ``a_ray, a_lat``
    per palm point from the session's own Kabsch residuals along and across the ray (their mean
    over three axes 1, so the variance's size stays the lifting's), re-estimated ``rounds``
    times. Solved by Gauss-Newton on SO(3) x R^3 from the weighted Kabsch fit (``steps`` steps)."""
    def fit(points, variance, template, axes):
        rotation, centre, var, ok = fit_palm(points, variance, template, axes)
        seen, w = _weights(variance, points)
        p = torch.nan_to_num(points)
        ray = p / torch.linalg.vector_norm(p, dim=-1, keepdim=True).clamp_min(1e-9)
        outer = ray.unsqueeze(-1) * ray.unsqueeze(-2)
        eye = torch.eye(3, dtype=p.dtype, device=p.device)
        a_ray = torch.ones(points.shape[:-3] + (1, points.shape[-2]), dtype=p.dtype, device=p.device)
        a_lat = a_ray.clone()
        R, t, fit_ok = weighted_kabsch(template, points, w)
        for _ in range(rounds):
            W = w[..., None, None] * ((eye - outer) / a_lat[..., None, None] + outer / a_ray[..., None, None])
            R, t = torch.nan_to_num(R), torch.nan_to_num(t)
            for _ in range(steps):
                q = (template @ R.transpose(-1, -2))  # (*, 6, 3) rotated template
                e = q + t.unsqueeze(-2) - p
                J = torch.cat((-_skew(q), eye.expand(*q.shape[:-1], 3, 3)), -1)  # (*, 6, 3, 6)
                JW = J.transpose(-1, -2) @ W
                H = (JW @ J).sum(-3) + 1e-12 * torch.eye(6, dtype=p.dtype, device=p.device)
                g = (JW @ e.unsqueeze(-1)).sum(-3)
                delta = -torch.linalg.solve(H, g)[..., 0]
                R = torch.linalg.matrix_exp(_skew(delta[..., :3])) @ R
                t = t + delta[..., 3:]
            # the session's residuals along and across the ray, per palm point, in the points' variances
            e = template @ R.transpose(-1, -2) + t.unsqueeze(-2) - p
            along = (e * ray).sum(-1)
            z_ray = torch.where(seen & fit_ok.unsqueeze(-1), along ** 2 * w, float("nan"))
            z_lat = torch.where(seen & fit_ok.unsqueeze(-1), ((e ** 2).sum(-1) - along ** 2) * w, float("nan"))
            r_ray = torch.nanmedian(z_ray, dim=-2, keepdim=True).values / 0.455
            r_lat = torch.nanmedian(z_lat, dim=-2, keepdim=True).values / 1.386
            mean = (r_ray + r_lat) / 3  # r_lat is two axes' sum
            a_ray = torch.nan_to_num(r_ray / mean, nan=1.0).clamp(0.05, 20.0)
            a_lat = torch.nan_to_num(r_lat / 2 / mean, nan=1.0).clamp(0.05, 20.0)
        R = torch.where(fit_ok[..., None, None], R, float("nan"))
        return R @ axes, centre, var, ok & fit_ok
    return fit


def drop_fit(row: int):
    def fit(points, variance, template, axes):
        variance = variance.clone()
        variance[..., row] = float("inf")
        return fit_palm(points, variance, template, axes)
    return fit


def equal_fit(points, variance, template, axes):
    return fit_palm(points, torch.where(torch.isfinite(variance), 1e-4, float("inf")).to(variance.dtype), template, axes)


def true_template_fit(d: dict):
    truth = torch.from_numpy(d["truth"]).double().movedim(0, 1)  # (2, F, 21, 3)
    ok = torch.isfinite(truth).all(-1)
    template = estimate_palm_template(truth[:, :, PALM], ok[:, :, PALM])[0]
    axes, _ = palm_axes(template, palmar_sign(truth, ok, torch.tensor(PALMAR_SIGN, dtype=truth.dtype)))
    template, axes = torch.nan_to_num(template).unsqueeze(1), torch.nan_to_num(axes).unsqueeze(1)

    def fit(points, variance, _template, _axes):
        return fit_palm(points, variance, template.to(points.dtype), axes.to(points.dtype))
    return fit


def true_points_fit(d: dict):
    truth = torch.from_numpy(d["truth"]).double().movedim(0, 1)[:, :, PALM]

    def fit(points, variance, template, axes):
        exact = torch.where(torch.isfinite(points), truth.to(points.dtype), float("nan"))
        return fit_palm(exact, variance, template, axes)
    return fit


def true_variance_fit(d: dict):
    R_true = bt.true_frames(d["truth"], "palm", (0, 9, 12))

    def fit(points, variance, template, axes):
        R, centre, var, ok = fit_palm(points, variance, template, axes)
        real = torch.full_like(var, float("nan"))
        for h in (0, 1):
            Rh = R[h].double().numpy()
            good = np.isfinite(Rh).all((-1, -2)) & np.isfinite(R_true[:, h]).all((-1, -2))
            if good.sum() > 3:
                C = bt.constant_offset(Rh[good], R_true[good, h])
                a = np.full(len(Rh), np.nan)
                a[good] = np.radians(bt.angle_deg(Rh[good] @ C.T, R_true[good, h]))
                real[h] = torch.from_numpy(a).to(var.dtype)
        return R, centre, torch.where(torch.isfinite(real), (real ** 2 / 3).clamp_min(1e-6), var), ok
    return fit


#: name -> (d -> replacement of fit_palm, or None for the stage's own; whether the 2D residual is taken out of the joints' sigma)
CANDIDATES = {
    "default": (lambda d: None, False),
    "equal": (lambda d: equal_fit, False),
    "irls": (lambda d: irls_fit(), False),
    "session-scale": (lambda d: session_scale_fit(), False),
    "no-thumb": (lambda d: drop_fit(PALM.index(1)), False),
    "anisotropic": (lambda d: anisotropic_fit(), False),
    "rigidity": (lambda d: rigidity_fit, False),
    "rotation-gate": (lambda d: "gate", False),
    "flat-sigma": (lambda d: None, True),
    "true-template": (true_template_fit, False),
    "true-points": (true_points_fit, False),
    "true-variance": (true_variance_fit, False),
}


@contextlib.contextmanager
def palm_fit_replaced(fit):
    """The stage with its palm fit replaced by ``fit`` (None: its own; ``"gate"``: its own palm
    fit, the rotation smoother with the positions' outlier gate, chi-square 3 dof p = 0.001)."""
    if fit is None:
        yield
        return
    name, original = ("rotation_smoother", stage.rotation_smoother) if fit == "gate" else ("fit_palm", stage.fit_palm)
    if fit == "gate":
        fit = lambda *a, **k: original(*a, **{**k, "gate": 16.27})  # noqa: E731
    setattr(stage, name, fit)
    try:
        yield
    finally:
        setattr(stage, name, original)


def candidate_rows(data: dict, names: list[str]) -> tuple[str, str]:
    """Table 3 (module notes): per scene (stdout) and the means per group (Markdown)."""
    cols = ("rot_median", "rot_p95", "off_median", "off_p95", "sensor_median", "max_step_deg")
    variants = (("rts", {}), ("none", {"filter": {"method": "none"}}))
    per_scene, means = [], {}
    for scene, d in data.items():
        truth = bt.Truth(d["truth"], d["moving"] & d["present"], d["present"], d["sensor"], 0.0)
        for name in names:
            make, flat = CANDIDATES[name]
            sigma = d["sigma"]
            if flat:
                sigma = sigma / torch.sqrt(1 + torch.nan_to_num(d["residual_px"], nan=0.0) ** 2 / PIXEL_SIGMA_PX ** 2)
            joints = bt.Joints(d["points"], d["valid"], sigma, d["source"])
            for variant, overrides in variants:
                with palm_fit_replaced(make(d)):
                    r = bt.evaluate(variant, overrides, joints, d["t"], truth, d["rate"])
                values = [r[c] for c in cols]
                per_scene.append(f"{scene:28s} {name:14s} {variant:4s} " + " ".join(f"{v:6.1f}" for v in values))
                means.setdefault((name, variant), {"simulated": [], "Leap": []})["Leap" if d["leap"] else "simulated"].append(values)
    lines = ["| candidate | filter | sim rot med / p95 | sim -off med / p95 | sim step | Leap rot med / p95 | Leap -off med / p95 "
             "| Leap sensor med | Leap step |", "|---|---|---|---|---|---|---|---|---|"]
    for (name, variant), groups in means.items():
        cells = []
        for group in ("simulated", "Leap"):
            a = np.array(groups[group], dtype=float) if groups[group] else np.full((1, len(cols)), np.nan)
            m = np.nanmean(a, 0)
            step = np.nanmax(a[:, 5]) if np.isfinite(a[:, 5]).any() else float("nan")
            cells.append(f"{m[0]:.1f} / {m[1]:.1f} | {m[2]:.1f} / {m[3]:.1f} | " +
                         (f"{m[4]:.1f} | " if group == "Leap" else "") + f"{step:.1f}")
        lines.append(f"| {name} | {variant} | " + " | ".join(cells) + " |")
    return "\n".join(per_scene), "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=8.0)
    parser.add_argument("--scenes", default=",".join(bt.SCENES))
    parser.add_argument("--leap", action="store_true")
    parser.add_argument("--leap-dir", default=str(bt.LEAP_DIR))
    parser.add_argument("--seeds", default="3", help="comma-separated simulation seeds")
    parser.add_argument("--candidates", default=",".join(CANDIDATES), help=f"comma-separated, from {list(CANDIDATES)}")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=RuntimeWarning)  # nan-means of hands a scene lacks
    args.seeds = [int(s) for s in args.seeds.split(",")]
    names = args.candidates.split(",")
    print(describe_machine())
    print(f"scenes {args.scenes or '-'}{' + leap recordings' if args.leap else ''}, {args.duration:g} s each, nominal noise, "
          f"seeds {args.seeds}; lifting: the default fit")
    with tempfile.TemporaryDirectory() as work:
        data = dict(lifted_scenes(args, Path(work)))
    print("\n1. per palm point (mm)\n" + point_table(data))
    print("\n2. per-frame palm fit on the lifted joints (deg)\n" + frame_table(data))
    scenes, summary = candidate_rows(data, names)
    print("\n3. candidates per scene: rot med, p95, -off med, p95, sensor med, largest step (deg)\n" + scenes)
    print("\nmeans over the scenes of each group (largest step: the largest)\n" + summary)


if __name__ == "__main__":
    main()
