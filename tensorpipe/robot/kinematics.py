"""The arm's kinematics, from roboticstoolbox-python's KUKA LBR iiwa 14 R820 URDF model.

Nothing here is hand-written kinematics: forward kinematics, Jacobians and the IK solver are
roboticstoolbox's (``models.URDF.LBR()``, ROS-Industrial's ``lbr_iiwa_14_r820`` description,
loaded from the ``rtb-data`` package, no network). This module adds what a trajectory check
needs around them: the base and tool transforms, and an FK check of every IK answer because the
``ik_*`` solvers can report success for a pose they did not reach.

Frames: ``world`` is the frame the trajectories are in (camera or a target frame); ``base`` is
the robot's base_link; ``flange`` is the URDF's ``tool0``; ``tcp`` is the gripper's tool centre.
"""

from __future__ import annotations

import atexit
import logging
import time
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .config import RobotConfig

log = logging.getLogger(__name__)

INSTALL_HINT = "the robot stage needs roboticstoolbox-python: pip install 'roboticstoolbox-python>=1.1'"

#: IK outcomes per sample
IK_OK, IK_JOINT_LIMIT, IK_UNREACHABLE = 0, 1, 2


@lru_cache(maxsize=None)
def _load_model(model: str):
    try:
        import roboticstoolbox as rtb
    except ImportError as exc:  # optional dependency of the `robot` extra
        raise ImportError(f"{INSTALL_HINT} ({exc})") from None
    if model != "iiwa14":
        raise ValueError(f"unknown arm model {model!r}; known: iiwa14")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = rtb.models.URDF.LBR()
    atexit.register(_release_models)
    return model


def _release_models() -> None:
    """Free the loaded models before the interpreter shuts down.

    roboticstoolbox caches some robot methods with ``functools.lru_cache`` on the class
    (``BaseRobot.get_path``, ``ets``, ``_getlink``, ``_get_limit_links``), so those caches hold every
    robot ever used, with its nanobind ``_ETSObj`` / ``spatialgeometry`` ``_Node`` objects. When
    torch is imported too, the interpreter's teardown leaves them alive until nanobind's own exit
    check runs, which then prints ``nanobind: leaked ...`` (about 70 lines) on every run. An
    ``atexit`` handler runs before that teardown: clearing the caches there frees the objects. One
    more ``_ETSObj`` is the default argument ``ets=ETS()`` of ``BaseLink.__init__`` / ``Link.__init__``;
    no link is made after this handler, so that default is dropped too.
    """
    import importlib

    try:
        link_module = importlib.import_module("roboticstoolbox.robot.Link")  # the package re-exports a class of that name
        from roboticstoolbox.ets._ETS import BaseETS
        from roboticstoolbox.robot.BaseRobot import BaseRobot
    except ImportError:
        return
    for attribute in vars(BaseRobot).values():
        cached = getattr(attribute, "fget", attribute)
        if hasattr(cached, "cache_clear"):
            cached.cache_clear()
    for cls in vars(link_module).values():
        init = getattr(cls, "__init__", None) if isinstance(cls, type) else None
        defaults = getattr(init, "__defaults__", None)
        if defaults and any(isinstance(d, BaseETS) for d in defaults):
            init.__defaults__ = tuple(None if isinstance(d, BaseETS) else d for d in defaults)
    _load_model.cache_clear()
    import gc

    gc.collect()


def rotation_angle(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Angle in radians between rotation matrices ``(*, 3, 3)`` and ``(*, 3, 3)``."""
    relative = np.swapaxes(r_a, -1, -2) @ r_b
    cosine = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cosine, -1.0, 1.0))


def wrap_angle(q: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``(-pi, pi]``."""
    return np.pi - np.mod(np.pi - q, 2 * np.pi)


@dataclass
class IkResult:
    """Inverse kinematics along a trajectory of ``N`` poses.

    Attributes:
        q: ``(N, 7)`` joint angles in radians, NaN where no solution within the limits exists.
        status: ``(N,)`` int8: IK_OK, IK_JOINT_LIMIT (reachable only outside the joint ranges),
            IK_UNREACHABLE (no joint angles reach the pose), -1 for samples not asked.
        position_error_m, orientation_error_deg: ``(N,)`` FK check of the answer (NaN if none).
        seconds_per_sample: wall time of the IK loop divided by the samples asked.
        track_breaks: samples where the warm-started track jumped or reached a range end and the
            arm's other answers were followed from there (see :meth:`Arm.ik`).
    """

    q: np.ndarray
    status: np.ndarray
    position_error_m: np.ndarray
    orientation_error_deg: np.ndarray
    seconds_per_sample: float
    track_breaks: int = 0


class Arm:
    """One arm: the URDF model placed at ``base`` (``(4, 4)``, base in world) with a tool."""

    def __init__(self, config: RobotConfig, base: np.ndarray):
        self.config = config
        self.robot = _load_model(config.arm.model)
        self.end = config.arm.flange_link
        self.base = np.asarray(base, dtype=float)
        self.base_inv = np.linalg.inv(self.base)
        self.flange_to_tcp = config.tool.flange_to_tcp
        self.tcp_to_flange = np.linalg.inv(self.flange_to_tcp)
        self.limits = config.arm.joint_limits_rad  # (7, 2)
        # the solver enforces the URDF's ranges; _accept() then checks the configured ones
        # (identical for the iiwa 14, see tests/robot/test_config.py)

    # ------------------------------------------------------------------ forward
    def fk_flange_base(self, q: np.ndarray) -> np.ndarray:
        """``(N, 7)`` radians -> ``(N, 4, 4)`` flange poses in the base frame (batched rtb fkine)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        poses = self.robot.fkine(q, end=self.end)
        return np.asarray(poses.A).reshape(len(q), 4, 4)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """``(N, 7)`` radians -> ``(N, 4, 4)`` TCP poses in the world frame."""
        return self.base @ self.fk_flange_base(q) @ self.flange_to_tcp

    def manipulability(self, q: np.ndarray) -> np.ndarray:
        """``(N, 7)`` radians -> ``(N,)`` Yoshikawa manipulability ``sqrt(det(J J^T))`` of rtb's
        6x7 flange Jacobian in the base frame (NaN where ``q`` is NaN).

        The determinant is taken here, batched, because rtb's ``manipulability(q, end=...)``
        returns 0 for this model with a named end link (rtb 1.5) and prints a warning with ``J=``.
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        finite = np.all(np.isfinite(q), axis=1)
        jacobians = np.full((len(q), 6, 7), np.nan)
        for i in np.flatnonzero(finite):
            jacobians[i] = self.robot.jacob0(q[i], end=self.end)
        gram = jacobians @ np.swapaxes(jacobians, -1, -2)
        out = np.full(len(q), np.nan)
        out[finite] = np.sqrt(np.clip(np.linalg.det(gram[finite]), 0.0, None))
        return out

    def link_points(self, q: np.ndarray) -> np.ndarray:
        """``(N, 7)`` radians -> ``(N, 6, 3)`` world points along the arm, base to TCP: base,
        A2 (shoulder), A4 (elbow), A6 (wrist), flange, TCP. Consecutive points are the capsule
        axes of the collision model."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        # frames of base_link, link_2, link_4, link_6 and tool0 in rtb's link order
        names = ["base_link", "link_2", "link_4", "link_6", self.end]
        out = np.full((len(q), 6, 3), np.nan)
        for i, qi in enumerate(q):
            if not np.all(np.isfinite(qi)):
                continue
            frames = [self.robot.fkine(qi, end=name).A for name in names]
            points = [f[:3, 3] for f in frames] + [(frames[-1] @ self.flange_to_tcp)[:3, 3]]
            homogeneous = np.c_[np.asarray(points), np.ones(6)]
            out[i] = (self.base @ homogeneous.T).T[:, :3]
        return out

    # ------------------------------------------------------------------ inverse
    def flange_targets(self, tcp_world: np.ndarray) -> np.ndarray:
        """``(N, 4, 4)`` TCP poses in the world -> ``(N, 4, 4)`` flange poses in the base frame."""
        return self.base_inv @ tcp_world @ self.tcp_to_flange

    def _fk_error(self, q: np.ndarray, target: np.ndarray) -> tuple[float, float]:
        reached = self.fk_flange_base(q)[0]
        position = float(np.linalg.norm(reached[:3, 3] - target[:3, 3]))
        angle = float(np.degrees(rotation_angle(reached[:3, :3], target[:3, :3])))
        return position, angle

    def _accept(self, solution, target: np.ndarray, within_limits: bool) -> np.ndarray | None:
        """The IK answer if FK confirms it (and, when asked, it respects the joint ranges)."""
        if not solution.success:
            return None
        q = wrap_angle(np.asarray(solution.q, dtype=float))
        position, angle = self._fk_error(q, target)
        if position > self.config.ik.position_tolerance_m or angle > self.config.ik.orientation_tolerance_deg:
            log.debug("IK reported success but FK misses by %.4f m / %.2f deg", position, angle)
            return None
        if within_limits and np.any((q < self.limits[:, 0]) | (q > self.limits[:, 1])):
            return None
        return q

    def _solve(self, target: np.ndarray, q0: np.ndarray | None, joint_limits: bool, searches: int):
        settings = self.config.ik
        return self.robot.ik_LM(
            target, end=self.end, q0=q0, ilimit=settings.iterations, slimit=searches,
            tol=1e-10, joint_limits=joint_limits,
        )

    def _near_limit(self, q: np.ndarray) -> bool:
        margin = np.deg2rad(self.config.arm.limit_margin_deg)
        return bool(np.any((q < self.limits[:, 0] + margin) | (q > self.limits[:, 1] - margin)))

    def _limit_cost(self, q: np.ndarray) -> float:
        """Joint-limit avoidance criterion (radians squared): ``1/2 sum(max(0, influence - d)^2)``
        over both ends of every range, ``d`` the distance to that end; zero outside the influence zone."""
        influence = np.deg2rad(self.config.ik.null_space_influence_deg)
        low = np.maximum(0.0, influence - (q - self.limits[:, 0]))
        high = np.maximum(0.0, influence - (self.limits[:, 1] - q))
        return 0.5 * float(np.sum(low ** 2 + high ** 2))

    def _refine(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Self-motion away from the joint-range ends, the pose held (gradient projection,
        Liegeois 1977): the iiwa's seventh joint leaves a one-dimensional family of joint angles
        per pose (the elbow circle); steps along ``(I - J+ J) (-grad cost)`` move along it without
        moving the flange to first order, and each step is pulled back onto the pose by the IK
        solver and kept only when FK confirms it and the cost went down.

        Without this a warm-started track drifts along the family wherever the least-squares
        steps push it, into a range end, after which the next pose has no continuous answer.
        """
        settings = self.config.ik
        cost = self._limit_cost(q)
        cap = np.deg2rad(settings.null_space_step_deg)
        influence = np.deg2rad(settings.null_space_influence_deg)
        for _ in range(settings.null_space_steps):
            if cost == 0.0:
                break
            push = (np.maximum(0.0, influence - (q - self.limits[:, 0]))
                    - np.maximum(0.0, influence - (self.limits[:, 1] - q)))  # -grad cost
            jacobian = self.robot.jacob0(q, end=self.end)
            dq = (np.eye(len(q)) - np.linalg.pinv(jacobian) @ jacobian) @ push
            largest = float(np.max(np.abs(dq)))
            if largest < 1e-9:  # the range end cannot be left without moving the flange
                break
            dq *= min(1.0, cap / largest)
            moved = self._accept(self._solve(target, q + dq, True, 1), target, True)
            if moved is None or self._limit_cost(moved) >= cost:
                break
            q, cost = moved, self._limit_cost(moved)
        return q

    def _follow(self, target: np.ndarray, previous: np.ndarray, refine: bool) -> np.ndarray | None:
        """The answer warm-started from ``previous`` (within the ranges, FK-checked), with
        self-motion away from the range ends if ``refine``."""
        q = self._accept(self._solve(target, previous, True, 1), target, True)
        return self._refine(q, target) if q is not None and refine else q

    def _solutions(self, target: np.ndarray, previous: np.ndarray | None) -> list[np.ndarray]:
        """Up to ``ik.candidates`` FK-checked answers within the ranges from different starts
        (``previous``, the configured start pose, then random ones), each refined."""
        settings = self.config.ik
        starts = [np.deg2rad(np.asarray(settings.start_deg, dtype=float))]
        if previous is not None:
            starts.insert(0, previous)
        found = []
        rng = self._restart_rng(target)
        for attempt in range(settings.searches):
            q0 = starts[attempt] if attempt < len(starts) else rng.uniform(self.limits[:, 0], self.limits[:, 1])
            q = self._accept(self._solve(target, q0, True, 1), target, True)
            if q is not None:
                found.append(self._refine(q, target))
                if len(found) >= settings.candidates:
                    break
        return found

    def _restart_rng(self, target: np.ndarray) -> np.random.Generator:
        """Random starts for ``target`` (``(4, 4)``) drawn from ``ik.seed`` and the target itself,
        so the answers at a sample do not depend on which samples were solved before it (a
        placement search, a subsample, the other hand): the same input gives the same verdicts."""
        key = np.frombuffer(np.round(np.asarray(target, dtype=np.float64), 9).tobytes(), dtype=np.uint32)
        return np.random.default_rng([int(self.config.ik.seed), *key.tolist()])

    def _global(self, target: np.ndarray, previous: np.ndarray | None) -> np.ndarray | None:
        """Best of several IK answers from different starts: a redundant arm reaches most poses
        with a whole family of joint angles, and the one kept should stay clear of the joint
        ranges (and close to ``previous``)."""
        found = self._solutions(target, previous)
        if not found:
            return None
        span = self.limits[:, 1] - self.limits[:, 0]

        def score(q: np.ndarray) -> float:
            clearance = np.min(np.minimum(q - self.limits[:, 0], self.limits[:, 1] - q) / span)
            distance = 0.0 if previous is None else float(np.max(np.abs(q - previous)))
            return clearance - 0.1 * distance

        return max(found, key=score)

    def _step_deg(self, q_a: np.ndarray, q_b: np.ndarray, intervals: int) -> float:
        """Largest joint move per sample interval (degrees) from ``q_a`` to ``q_b`` over
        ``intervals`` intervals: what the feasibility check sees after interpolating the gap."""
        return float(np.degrees(np.max(np.abs(q_b - q_a)))) / intervals

    def _unbroken(self, targets: np.ndarray, rows: np.ndarray, seed: np.ndarray) -> int:
        """How many of ``rows`` (at most ``ik.start_lookahead_samples``) a plain warm-started
        track from ``seed`` at ``rows[0]`` follows before an answer fails, reaches a range end or
        jumps."""
        settings = self.config.ik
        previous, count = seed, 1
        for before, row in zip(rows[:settings.start_lookahead_samples], rows[1:settings.start_lookahead_samples]):
            q = self._follow(targets[row], previous, False)
            if q is None or self._near_limit(q) or \
                    self._step_deg(previous, q, int(row - before)) > settings.max_joint_step_deg:
                break
            previous, count = q, count + 1
        return count

    def _first_answer(self, targets: np.ndarray, rows: np.ndarray) -> np.ndarray | None:
        """The answer for ``rows[0]`` to start the track from: of the arm's answers there (clear
        of the range ends), the one whose track goes furthest unbroken (ties: the clearest)."""
        options = [q for q in self._solutions(targets[rows[0]], None) if not self._near_limit(q)]
        if not options:
            return self._global(targets[rows[0]], None)
        span = self.limits[:, 1] - self.limits[:, 0]

        def clearance(q: np.ndarray) -> float:
            return float(np.min(np.minimum(q - self.limits[:, 0], self.limits[:, 1] - q) / span))

        best, best_length = None, -1
        full = min(len(rows), self.config.ik.start_lookahead_samples)
        for q in sorted(options, key=clearance, reverse=True):
            length = self._unbroken(targets, rows, q)
            if length > best_length:
                best, best_length = q, length
            if length >= full:  # unbroken as far as it looks: no clearer option can beat it
                break
        return best

    def _forward(self, targets: np.ndarray, rows: np.ndarray, previous: np.ndarray | None, bar=None) -> list:
        """The warm-started track over ``rows`` (indices into ``targets``): per row an answer or
        None; until a row is solved (without ``previous``) each row starts from :meth:`_first_answer`."""
        track = []
        for position, i in enumerate(rows):
            if bar is not None:
                bar.update()
            if previous is None:
                q = self._first_answer(targets, rows[position:])
                track.append(q)
                previous = q
                continue
            # a sample at a range end stays in the track: ik() repairs it from the other
            # branches followed backwards (switching here would be a step, not a move)
            q = self._follow(targets[i], previous, False)
            if q is None:
                q = self._global(targets[i], previous)
            track.append(q)
            if q is not None:
                previous = q
        return track

    def _branch_tracks(self, targets: np.ndarray, rows: np.ndarray, at: int, seed: np.ndarray,
                       candidates: list[list[np.ndarray]]) -> list:
        """A track through row position ``at`` started from ``seed``: followed backwards and
        forwards (at most ``ik.repair_samples`` each way) until an answer fails, leaves the
        ranges' margin, moves more than ``max_joint_step_deg`` per interval or meets one of the
        ``candidates`` already known there (within 0.5 degrees: from there on it is that track).
        Per row position the answer or None."""
        settings = self.config.ik
        track = [None] * len(rows)
        track[at] = seed
        for direction in (-1, 1):
            previous, position = seed, at
            for _ in range(settings.repair_samples):
                position += direction
                if not 0 <= position < len(rows):
                    break
                q = self._follow(targets[rows[position]], previous, True)
                gap = abs(int(rows[position]) - int(rows[position - direction]))
                if q is None or self._near_limit(q) or self._step_deg(previous, q, gap) > settings.max_joint_step_deg:
                    break
                track[position] = q
                previous = q
                if any(np.max(np.abs(q - c)) < np.deg2rad(0.5) for c in candidates[position]):
                    break
        return track

    def _choose(self, rows: np.ndarray, candidates: list[list[np.ndarray]], t: np.ndarray | None) -> list:
        """Per row position one of its candidates: the sequence with the fewest jumps, then the
        fewest samples at a range end, then the shortest duration at the joints' speed limits
        (each move takes ``max(interval, max_j |dq_j| / v_max_j)``; with no times ``t``, the
        least joint motion): dynamic programming over the candidates of consecutive solved rows,
        a ladder graph as in Cartesian path planners. The duration is what time scaling will
        have to give the path, so the choice does not trade a sample at a range end for a
        path that has to be slowed down much."""
        settings = self.config.ik
        solved = [p for p in range(len(rows)) if candidates[p]]
        chosen = [None] * len(rows)
        if not solved:
            return chosen
        jump_cost, limit_cost = 1e6, 1e3  # lexicographic: jumps >> samples at a range end >> seconds
        v_max = self.config.arm.velocity_limits_rad_s

        def node(q):
            return limit_cost if self._near_limit(q) else 0.0

        total = [np.array([node(q) for q in candidates[solved[0]]])]
        back = []
        for before, after in zip(solved[:-1], solved[1:]):
            gap = int(rows[after]) - int(rows[before])
            moves = np.array([[b - a for a in candidates[before]] for b in candidates[after]])  # (after, before, 7)
            steps = np.degrees(np.max(np.abs(moves), axis=-1)) / gap
            if t is None:
                edges = steps
            else:
                interval = float(t[rows[after]] - t[rows[before]])
                edges = np.maximum(interval, np.max(np.abs(moves) / v_max, axis=-1))
            edges = edges + jump_cost * (steps > settings.max_joint_step_deg)
            paths = total[-1][None, :] + edges  # (after, before)
            back.append(np.argmin(paths, axis=1))
            total.append(paths[np.arange(len(candidates[after])), back[-1]]
                         + np.array([node(q) for q in candidates[after]]))
        pick = int(np.argmin(total[-1]))
        for k in range(len(solved) - 1, -1, -1):
            chosen[solved[k]] = candidates[solved[k]][pick]
            if k:
                pick = int(back[k - 1][pick])
        return chosen

    def ik(self, tcp_world: np.ndarray, q_start: np.ndarray | None = None, ask: np.ndarray | None = None,
           t: np.ndarray | None = None, progress: str | None = None) -> IkResult:
        """Joint angles for ``(N, 4, 4)`` TCP poses (world) that the arm can move through continuously.

        Args:
            tcp_world: ``(N, 4, 4)`` target TCP poses in the world frame, metres.
            q_start: ``(7,)`` radians to warm-start the first sample (default: a global search).
            ask: ``(N,)`` bool, samples to solve (others get status -1 and NaN).
            t: ``(N,)`` seconds; where given, the repaired sequence is the quickest to follow at
                the joints' speed limits rather than the one with the least joint motion.
            progress: label of a progress bar on stderr (tqdm, shown on a terminal only); None: none.

        rtb's IK is one pose per call (its C++ Levenberg-Marquardt solver). First a track
        warm-started from each previous answer (the least joint motion), started from the first
        sample's answer that it can follow furthest (:meth:`_first_answer`). Where that track
        breaks (a jump of more than ``max_joint_step_deg`` or a sample at a range end) the arm's
        other answers at that sample are followed backwards and forwards from there, with
        self-motion away from the range ends (:meth:`_refine`), and the answers kept are the
        sequence with the fewest jumps, then range-end samples, then the shortest duration
        (:meth:`_choose`): a warm start that ran into a dead end of its branch is re-solved on a
        branch that passes. Every answer kept is confirmed by FK. A sample without an answer within the ranges is a
        joint-limit failure if it solves with the ranges switched off, unreachable if not.
        """
        targets = self.flange_targets(np.asarray(tcp_world, dtype=float))
        n = len(targets)
        ask = np.ones(n, dtype=bool) if ask is None else np.asarray(ask, dtype=bool)
        q_out = np.full((n, 7), np.nan)
        status = np.full(n, -1, dtype=np.int8)
        position_error = np.full(n, np.nan)
        angle_error = np.full(n, np.nan)
        started = time.perf_counter()
        rows = np.flatnonzero(ask)
        from tqdm.auto import tqdm

        bar = tqdm(total=len(rows), desc=progress, unit="sample", leave=False, disable=None if progress else True)
        forward = self._forward(targets, rows, None if q_start is None else np.asarray(q_start, dtype=float), bar)
        bar.close()
        candidates = [[q] if q is not None else [] for q in forward]
        settings = self.config.ik
        breaks = 0
        last = None  # position of the previous solved row
        bar = tqdm(total=len(rows), desc=f"{progress} (repairs)" if progress else None, unit="sample", leave=False,
                   disable=None if progress else True)
        for position, q in enumerate(forward):
            bar.update()
            if q is None:
                continue
            jumped = last is not None and self._step_deg(
                forward[last], q, int(rows[position] - rows[last])) > settings.max_joint_step_deg
            limited = self._near_limit(q) and (last is None or not self._near_limit(forward[last]))
            last = position
            if not (jumped or limited):
                continue
            breaks += 1
            # the track's own answer, moved along its elbow circle away from the range end, and
            # the arm's other answers there
            target = targets[rows[position]]
            seeds = [q, self._refine(q, target)] + [s for s in self._solutions(target, None) if not self._near_limit(s)]
            for seed in seeds:
                for p, answer in enumerate(self._branch_tracks(targets, rows, position, seed, candidates)):
                    if answer is not None and not any(np.allclose(answer, c, atol=1e-6) for c in candidates[p]):
                        candidates[p].append(answer)
        bar.close()
        chosen = self._choose(rows, candidates, None if t is None else np.asarray(t, dtype=float))
        for i, q in zip(rows, chosen):
            target = targets[i]
            if q is not None:
                status[i] = IK_OK
                q_out[i] = q
                position_error[i], angle_error[i] = self._fk_error(q, target)
                continue
            free = self._accept(self._solve(target, None, False, settings.searches), target, False)
            status[i] = IK_JOINT_LIMIT if free is not None else IK_UNREACHABLE
        seconds = (time.perf_counter() - started) / len(rows) if len(rows) else 0.0
        return IkResult(q_out, status, position_error, angle_error, seconds, breaks)
