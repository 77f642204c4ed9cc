"""Both hands' online lifting, then per hand: palm frame and aperture -> causal filter -> grasp.

The same stages as ``tensorpipe process`` (:mod:`handtraj.tensorpipe.process.trajectory`), in
their causal form, each frame using only the frames before it:

1. **Lifting** (:class:`OnlineLift`, both hands in one solve as offline: the solver's cost is
   mostly per call, not per hand): :class:`~handtraj.kernels.handfit.OnlineHandFit` (warm-started,
   table bone lengths until ``fit.calibration_frames`` frames with a hand were seen, then the
   person's lengths, frozen). Its per-joint sigma gives the measurement variances, as offline
   (:func:`~handtraj.tensorpipe.process.trajectory.joint_variance`). Then per hand (:class:`HandState`):
2. **Per frame**: position (``trajectory.position``: the keypoint, or the fitted palm centre),
   orientation (the person's palm template fitted by weighted Kabsch, ``kernels.palm``; the
   template and the palm's side are built from the first ``palm.calibration_frames`` frames with
   enough palm points (``kernels.palm.palm_usable``), then frozen, and built again whenever the
   fit's model of that hand changes (its wrist start, the person's bone lengths:
   ``LiftedFrame.revision``); before ``palm.min_frames`` such frames there is no orientation) or the
   thesis triple (``trajectory.orientation_method: triple``), thumb-index aperture. A frame whose
   orientation disagrees with most of the frames of the last ``orientation_outlier_window_s``
   (``kernels.orientation.rotation_outliers`` on the past only) is dropped.
3. **Causal filter**: the forward Kalman filter of ``filter.zero_phase: false`` (positions and
   aperture, ``kernels.kalman.kalman_filter``, the same outlier gate) and its error-state form on
   SO(3) (``rotation_smoother(causal=True)``), carried from sample to sample, so the output equals
   the offline forward filter run over the same measurements.
4. **Grasp**: the hysteresis of ``kernels.gripper.grasp_state`` on the filtered aperture.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from handtraj.kernels.gripper import aperture as hand_aperture
from handtraj.kernels.gripper import grasp_state
from handtraj.kernels.handfit import OnlineHandFit, edge_lengths_from_bones, table_palm_spans
from handtraj.kernels.kalman import RotationResult, kalman_filter, rotation_smoother
from handtraj.kernels.orientation import frames_from_keypoints, rotation_outliers, rotation_to_quaternion
from handtraj.kernels.palm import (PALM_KEYPOINTS, PALMAR_SIGN, estimate_palm_template, fit_palm, palm_axes, palm_usable,
                                   palmar_sign, rotation_variance)
from handtraj.tensorpipe.hand import angle_limits_tensor, bone_lengths_tensor
from handtraj.tensorpipe.process.lifting import HANDEDNESS, fit_weights
from handtraj.tensorpipe.process.trajectory import joint_variance

#: one degree of freedom against the 3-dof gate: the same tail probability (as process.trajectory)
APERTURE_GATE_RATIO = 10.83 / 16.27
_PALM = list(PALM_KEYPOINTS)
_NAN = float("nan")


def warm_up_solver() -> None:
    """Pay torch's one-off cost of a first optimiser step before the camera starts.

    torch's first ``Optimizer.step`` imports its compiler stack (torch._dynamo, sympy: seconds on a
    busy CPU); in the live loop that would hold the first frames for that long.
    """
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([x], max_iter=2)

    def closure() -> Tensor:
        optimiser.zero_grad()
        energy = ((x - 1.0) ** 2).sum()
        energy.backward()
        return energy

    optimiser.step(closure)


@dataclass
class HandPose:
    """One hand's live output for one frame.

    Attributes:
        valid: position and orientation measured this frame (as a valid ``process`` sample).
        position: ``(3,)`` metres, camera frame (OpenCV), causally filtered; None when not valid.
        quaternion: ``(4,)`` unit, **w first**, hand axes ``[x y z]`` as the columns of ``R`` in the
            camera frame; None when not valid.
        aperture: thumb-tip to index-tip, metres, filtered; None where a tip is not seen.
        grasp: the gripper state (hysteresis); None where ``aperture`` is None.
        calibrated: the fit uses the person's bone lengths (frozen), no longer the table hand's.
        raw_position, raw_quaternion: the unfiltered per-frame measurement (None when missing).
        timings: seconds spent in ``smooth`` (this class) on this frame.
    """

    valid: bool
    position: list[float] | None
    quaternion: list[float] | None
    aperture: float | None
    grasp: bool | None
    calibrated: bool
    raw_position: list[float] | None = None
    raw_quaternion: list[float] | None = None
    timings: dict[str, float] = field(default_factory=dict)


class CausalChannels:
    """The forward Kalman filter of scalar channels, one sample at a time (``kernels.kalman``).

    The state after each sample is carried into the next call as ``kalman_filter``'s prior, so the
    result equals one forward pass over all samples. The filter starts at the first measured sample.
    """

    def __init__(self, channels: int, psd: float, order: int, gate: float | None, pooled: bool) -> None:
        self.channels, self.psd, self.order, self.gate, self.pooled = channels, psd, order, gate, pooled
        self.mean: Tensor | None = None  # (C, n)
        self.covariance: Tensor | None = None  # (C, n, n)
        self.t: float | None = None

    def step(self, t: float, z: Tensor, variance: Tensor) -> Tensor | None:
        """``z (C,)`` with ``variance (C,)`` (inf / NaN = missing) at ``t`` s; the filtered ``(C,)`` or None before any measurement."""
        z, variance = z.double().reshape(self.channels, 1), variance.double().reshape(self.channels, 1)
        measured = bool((torch.isfinite(z) & torch.isfinite(variance)).all())
        gate_dim = 0 if self.pooled else None
        if self.mean is None:
            if not measured:
                return None
            result = kalman_filter(z, variance, torch.tensor([t], dtype=torch.float64), self.psd, self.order,
                                   gate=self.gate, gate_dim=gate_dim)
        else:
            nan = torch.full_like(z, _NAN)
            result = kalman_filter(torch.cat((nan, z), -1), torch.cat((torch.full_like(z, math.inf), variance), -1),
                                   torch.tensor([self.t, t], dtype=torch.float64), self.psd, self.order,
                                   initial_mean=self.mean, initial_covariance=self.covariance,
                                   gate=self.gate, gate_dim=gate_dim)
        self.mean, self.covariance, self.t = result.mean[:, -1], result.covariance[:, -1], t
        return self.mean[:, 0]


class CausalRotation:
    """The forward error-state filter on SO(3) (``rotation_smoother(causal=True)``), one sample at a time."""

    def __init__(self, psd: float, order: int) -> None:
        self.psd, self.order = psd, order
        self.state: RotationResult | None = None
        self.t: float | None = None

    def step(self, t: float, q: Tensor | None, variance: float) -> Tensor | None:
        """``q (4,)`` w first (None = missing) with its per-axis variance rad^2; the filtered ``(4,)``."""
        measured = q is not None and math.isfinite(variance) and variance > 0
        if self.state is None:
            if not measured:
                return None
            self.state = rotation_smoother(q.double()[None], torch.tensor([variance], dtype=torch.float64),
                                           torch.tensor([t], dtype=torch.float64), self.psd, self.order, causal=True)
        else:
            sample = q.double() if measured else torch.full((4,), _NAN, dtype=torch.float64)
            qs = torch.stack((torch.full((4,), _NAN, dtype=torch.float64), sample))
            var = torch.tensor([math.inf, variance if measured else math.inf], dtype=torch.float64)
            self.state = rotation_smoother(qs, var, torch.tensor([self.t, t], dtype=torch.float64), self.psd,
                                           self.order, causal=True, initial=self.state)
            self.state = RotationResult(*(x[-1:] for x in (self.state.quaternion, self.state.rates,
                                                           self.state.variance, self.state.covariance)))
        self.t = t
        return self.state.quaternion[-1]


class PalmCalibration:
    """The person's palm template and palm side, from the first complete palm frames, then frozen."""

    def __init__(self, hand: int, calibration_frames: int, min_frames: int) -> None:
        self.hand, self.calibration_frames, self.min_frames = hand, calibration_frames, min_frames
        self._points: list[Tensor] = []  # (21, 3) per frame with enough palm points
        self._valid: list[Tensor] = []
        self.template: Tensor | None = None  # (6, 3)
        self.axes: Tensor | None = None  # (3, 3)
        self.frozen = False

    def restart(self) -> None:
        """Build the template again from the next frames (the fit's bone lengths changed); the
        current one stays in use until the new one has ``min_frames`` frames."""
        self._points, self._valid, self.frozen = [], [], False

    def update(self, points: Tensor, valid: Tensor) -> None:
        if self.frozen or not bool(palm_usable(points[_PALM], valid[_PALM])):
            return
        self._points.append(points)
        self._valid.append(valid)
        count = len(self._points)
        # rebuilt at min_frames, then each time the frames doubled, and at the end: a few times in all
        if count < self.min_frames or (count < self.calibration_frames and count & (count - 1) and count != self.min_frames):
            return
        P, V = torch.stack(self._points), torch.stack(self._valid)
        template, _ = estimate_palm_template(P[:, _PALM], V[:, _PALM], min_frames=self.min_frames)
        sign = palmar_sign(P, V, torch.tensor(PALMAR_SIGN[self.hand], dtype=P.dtype))
        axes, ok = palm_axes(template, sign)
        if bool(ok) and bool(torch.isfinite(template).all()):
            self.template, self.axes = template, axes
        if len(self._points) >= self.calibration_frames:
            self.frozen, self._points, self._valid = True, [], []


@dataclass
class LiftedFrame:
    """Both hands' 3D joints of one frame: ``points (2, 21, 3)`` m, ``valid (2, 21)``, ``sigma (2, 21)`` m,
    ``calibrated`` (the person's bone lengths in use), ``revision (2,)`` int64 the count of changes of each
    hand's model (wrist start, lengths: ``OnlineHandFit.revision``), ``seconds`` the solve took,
    ``calibrating`` whether a calibration fit ran on the background worker while it did."""

    points: Tensor
    valid: Tensor
    sigma: Tensor
    calibrated: bool
    revision: Tensor
    seconds: float
    calibrating: bool = False


class OnlineLift:
    """The online fit of both hands (left, right) of a live stream; :meth:`step` once per frame, in time order.

    Args:
        camera: the registered frame's intrinsics.
        config: the processing settings (hand model, ``fit`` noise scales, ``itp.angle_margin_deg``).
        fit: ``LiveSettings.fit`` (iterations, window, calibration frames).
        lossless: the pipeline's queues wait (``fit.background: auto`` then calibrates in the step).
    """

    def __init__(self, camera, config, fit, lossless: bool = False) -> None:
        table = bone_lengths_tensor(config.hand, torch.float64, "cpu")
        prior = edge_lengths_from_bones(table, table_palm_spans(table))
        limits = angle_limits_tensor(config.hand, config.itp.angle_margin_deg, torch.float64, "cpu")
        self.fit = OnlineHandFit(camera, prior, limits, replace(fit_weights(config), iterations=fit.iterations, solver=fit.solver),
                                 handedness=HANDEDNESS.double(), window=fit.window,
                                 calibration_frames=fit.calibration_frames, compile=fit.compile,
                                 background=fit.calibration_mode(lossless),
                                 background_nice=fit.background_nice,
                                 lag=fit.lag, wrist_check_frames=fit.wrist_check_frames)

    @property
    def compiles(self) -> bool:
        """The online fit's energy is (to be) compiled (``fit.compile``)."""
        return self.fit.compile

    def warm_up(self) -> bool:
        """Compile the solve before the first frame when ``fit.compile`` (see ``OnlineHandFit.warm_up``);
        True when the compiled solve is in use."""
        return self.fit.warm_up(hands=2, dtype=torch.float64)

    def close(self) -> None:
        """Stop the calibration's worker (its process, with ``fit.background: process``)."""
        self.fit.close()

    @property
    def lag(self) -> int:
        """Frames a lifted frame waits for (``fit.lag``): :meth:`step` returns the frame this many steps back."""
        return self.fit.lag

    def step(self, t: float, keypoints: Tensor, measured_depth: Tensor) -> LiftedFrame | None:
        """``keypoints (2, 21, 3)`` pixels + confidence (NaN / 0 missing), ``measured_depth (2, 21)`` m, at ``t`` s.

        Returns the lifted frame ``lag`` steps back (None for the first ``lag`` steps; :meth:`flush` at the end)."""
        tick = time.perf_counter()
        calibrating = self.fit.calibrating
        keypoints = keypoints.double()
        fitted = self.fit.step(keypoints[..., :2], keypoints[..., 2], measured_depth.double(), t)
        return None if fitted is None else self._lifted(fitted, time.perf_counter() - tick, calibrating)

    def flush(self) -> list[LiftedFrame]:
        """The frames the lag still holds at the end of the stream, oldest first."""
        return [self._lifted(fitted, 0.0) for fitted in self.fit.flush()]

    def _lifted(self, fitted, seconds: float, calibrating: bool = False) -> LiftedFrame:
        points, valid = fitted.points[0].double(), fitted.valid[0]
        return LiftedFrame(points, valid & torch.isfinite(points).all(-1), fitted.sigma_m[0].double(),
                           self.fit.calibrated, self.fit.revision.clone(), seconds, calibrating)


class HandState:
    """The live state of one hand after the lifting (``hand`` 0 = left, 1 = right); :meth:`step` once per frame.

    Args:
        hand: 0 left, 1 right (the palm's default side).
        config: the processing settings (``ProcessingConfig``: trajectory, filter, gripper).
        palm: ``LiveSettings.palm``.
    """

    def __init__(self, hand: int, config, palm) -> None:
        self.hand, self.config = hand, config
        f = config.filter
        order, psd_position, psd_rotation = (3, f.jerk_psd, f.angular_jerk_psd) if f.model == "ca" else \
            (2, f.acceleration_psd, f.angular_acceleration_psd)
        gate = f.outlier_gate
        self.position_filter = CausalChannels(3, psd_position, order, gate, pooled=True)
        self.aperture_filter = CausalChannels(1, psd_position, order, None if gate is None else gate * APERTURE_GATE_RATIO,
                                              pooled=False)
        self.rotation_filter = CausalRotation(psd_rotation, order)
        self.palm = PalmCalibration(hand, palm.calibration_frames, palm.min_frames)
        # recent valid raw rotations for the causal orientation-outlier test
        self._recent: list[tuple[float, Tensor]] = []
        self._grasp = False
        self._last_q: Tensor | None = None
        self._revision = 0  # the fit's model revision the palm template was built with

    # ------------------------------------------------------------------ stage 2
    def _measure(self, points: Tensor, valid: Tensor, variance: Tensor):
        """Position, rotation, aperture (+ variances) of one frame; None where not available."""
        traj = self.config.trajectory
        self.palm.update(points, valid)
        rotation = rotation_var = centre = centre_var = None
        if traj.orientation_method == "palm" or traj.position == "palm_centre":
            if self.palm.template is not None:
                R, c, rv, ok = fit_palm(points[_PALM], variance[_PALM], self.palm.template, self.palm.axes)
                if bool(ok) and math.isfinite(float(rv)):
                    palm_var = variance[[_PALM[r] for r in (0, 2, 3, 4, 5)]]
                    centre_var = float(1.0 / torch.where(torch.isfinite(palm_var), 1.0 / palm_var, 0.0).sum())
                    centre = c
                    if traj.orientation_method == "palm":
                        rotation, rotation_var = R, float(rv)
        if traj.orientation_method == "triple":
            R, ok = frames_from_keypoints(points[None], traj.orientation_keypoints)
            tri = list(traj.orientation_keypoints)
            rv = rotation_variance((points[tri] - points[tri].mean(0))[None], variance[tri][None])
            if bool(ok[0]) and math.isfinite(float(rv[0])):
                rotation, rotation_var = R[0], float(rv[0])
        if traj.position == "palm_centre":
            position, position_var = centre, centre_var
        else:
            k = traj.position_keypoint
            position, position_var = (points[k], float(variance[k])) if bool(valid[k]) else (None, None)
        ap, ap_ok = hand_aperture(points, valid)
        aperture = (float(ap), float(variance[4] + variance[8])) if bool(ap_ok) else None
        return position, position_var, rotation, rotation_var, aperture

    def _outlier(self, t: float, rotation: Tensor) -> bool:
        traj = self.config.trajectory
        window = traj.orientation_outlier_window_s
        if window <= 0:
            return False
        self._recent = [(s, R) for s, R in self._recent if t - s <= window]
        times = torch.tensor([s for s, _ in self._recent] + [t], dtype=torch.float64)
        stack = torch.stack([R for _, R in self._recent] + [rotation])
        flags = rotation_outliers(stack, torch.ones(len(times), dtype=torch.bool), times, window_s=window,
                                  max_rate_rad_s=math.radians(traj.max_turn_rate_deg_s),
                                  noise_rad=math.radians(traj.orientation_noise_deg))
        outlier = bool(flags[-1])
        if not outlier:
            self._recent.append((t, rotation))
        return outlier

    # ------------------------------------------------------------------ one frame
    def step(self, t: float, points: Tensor, valid: Tensor, sigma: Tensor, calibrated: bool,
             revision: int = 0) -> HandPose:
        """One frame of this hand.

        Args:
            t: capture time, seconds (strictly increasing from call to call).
            points: ``(21, 3)`` lifted joints, metres, camera frame. valid: ``(21,)`` bool.
            sigma: ``(21,)`` the fit's per-joint sigma, metres. calibrated: the fit's lengths are the person's.
            revision: the count of changes of this hand's model in the fit (``LiftedFrame.revision``).
        """
        tick = time.perf_counter()
        if revision != self._revision:
            # the joints now come from the person's bones, or the wrist moved behind the knuckles
            # (or back): so must the template
            self.palm.restart()
            self._revision = revision
        variance = joint_variance(valid, self.config, joint_sigma_m=sigma)
        position, position_var, rotation, rotation_var, aperture = self._measure(points, valid, variance)
        valid_pose = position is not None and rotation is not None and not self._outlier(t, rotation)
        # as offline: a measured position feeds its filter whatever the rotation, a rotation only in a valid pose
        z = position if position is not None else torch.full((3,), _NAN, dtype=torch.float64)
        q_raw = rotation_to_quaternion(rotation) if rotation is not None else None
        position_f = self.position_filter.step(t, z, torch.full((3,), position_var if position is not None else math.inf))
        q_f = self.rotation_filter.step(t, q_raw if valid_pose else None, rotation_var if valid_pose else math.inf)
        ap_value, ap_var = aperture if aperture is not None else (_NAN, math.inf)
        ap_f = self.aperture_filter.step(t, torch.tensor([ap_value]), torch.tensor([ap_var]))
        grasp = None
        if aperture is not None and ap_f is not None:
            # the kernel's hysteresis, with the previous state as a decisive sample before this one
            close_m, open_m = self.config.gripper.close_m, self.config.gripper.open_m
            previous = 0.5 * close_m if self._grasp else 2.0 * open_m
            self._grasp = bool(grasp_state(torch.tensor([previous, float(ap_f[0])]), torch.tensor([True, True]),
                                           close_m, open_m)[-1])
            grasp = self._grasp
        if q_f is not None and self._last_q is not None and float((q_f * self._last_q).sum()) < 0:
            q_f = -q_f  # sign-continuous over time, as the offline output (q and -q are one rotation)
        if q_f is not None:
            self._last_q = q_f
        done = time.perf_counter()
        return HandPose(
            valid=valid_pose,
            position=position_f.tolist() if valid_pose and position_f is not None else None,
            quaternion=q_f.tolist() if valid_pose and q_f is not None else None,
            aperture=float(ap_f[0]) if valid_pose and aperture is not None and ap_f is not None else None,
            grasp=grasp if valid_pose else None,
            calibrated=calibrated,
            raw_position=position.tolist() if position is not None else None,
            raw_quaternion=q_raw.tolist() if q_raw is not None else None,
            timings={"smooth": done - tick},
        )
