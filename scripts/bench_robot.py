"""IK time per sample along a trajectory: warm-started (the feasibility check) vs cold starts.

    .venv/bin/python scripts/bench_robot.py [--samples 300] [--simulated] [OUT ...]

Prints the machine setup, then for a synthetic 30 Hz trajectory (and each processing output
``OUT`` given) the feasibility verdict and IK milliseconds per sample, warm-started from the
previous sample and, as the reference in the same run, solved from scratch per sample.
``--simulated``: verdicts on the simulator's ground-truth hand poses (traction, periodic,
torsion; one and two hands; 10 s at 30 Hz), raw and low-passed as ``process`` does (1 Hz,
order 6, zero phase), without rendering or detection.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from scipy.spatial.transform import Rotation

from handtraj.tensorpipe.robot.config import load_robot_config
from handtraj.tensorpipe.robot.feasibility import check_feasibility
from handtraj.tensorpipe.robot.kinematics import Arm
from handtraj.tensorpipe.process.outputs import Trajectory


def machine() -> str:
    import roboticstoolbox

    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            cpu = next(line.split(":", 1)[1].strip() for line in handle if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
            f"roboticstoolbox {roboticstoolbox.__version__}")


def synthetic(samples: int) -> Trajectory:
    """A periodic-like movement: 8 cm figure of eight, gripper pointing down turning +-30 deg, 30 Hz."""
    t = np.arange(samples) / 30.0
    phase = 2 * np.pi * t / 4.0
    matrices = np.tile(np.eye(4), (samples, 1, 1))
    matrices[:, :3, 3] = np.c_[0.08 * np.sin(phase), 0.1 + 0.04 * np.sin(2 * phase), 1.2 + 0.03 * np.cos(phase)]
    turn = Rotation.from_euler("z", (30 * np.sin(phase))[:, None], degrees=True)
    matrices[:, :3, :3] = (Rotation.from_euler("x", -90, degrees=True) * turn).as_matrix()
    return Trajectory.from_matrices(t, matrices, hand="right")


def _print_report(label: str, report) -> None:
    for hand, check in report.arms.items():
        s = check.summary()
        bad = {k: v for k, v in s["counts"].items() if v}
        scaled = "" if s["scaled_duration_s"] is None else f" -> {s['scaled_duration_s']:.2f} s scaled"
        print(f"{label} {hand}: feasible={s['feasible']} after_time_scaling={s['feasible_after_time_scaling']} "
              f"ok {s['ok']}/{s['checked']} failing {bad} duration {s['duration_s']:.2f} s{scaled} "
              f"IK {1000 * s['ik_seconds_per_sample']:.3f} ms/sample")
    clearance = (report.collision or {}).get("min_clearance_m")
    if clearance is not None:
        print(f"{label}: arm-arm min clearance {clearance:.3f} m")


def simulated(config, seconds: float = 10.0, rate_hz: float = 30.0) -> None:
    import torch

    from handtraj.tensorpipe.process.filters import lowpass, smooth_quaternions
    from handtraj.tensorpipe.config import load_processing_config
    from handtraj.tensorpipe.simulate.config import load_simulation_config
    from handtraj.tensorpipe.simulate.motions import Performance

    processing = load_processing_config()
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    for motion in ("traction", "periodic", "torsion"):
        for hands in (1, 2):
            sim = load_simulation_config(overrides={"motion": motion, "hands": hands})
            state = Performance(sim, processing.hand, np.random.default_rng(0)).state(t)
            for label in ("raw", "filtered"):
                trajectories = {}
                for index, hand in enumerate(("left", "right")):
                    matrices = np.tile(np.eye(4), (len(t), 1, 1))
                    matrices[:, :3, :3] = state.hand_rotation[:, index]
                    matrices[:, :3, 3] = state.keypoints[:, index, processing.trajectory.position_keypoint]
                    trajectory = Trajectory.from_matrices(t, matrices, hand=hand)
                    if label == "filtered":
                        cut, order = processing.filter.cutoff_hz, processing.filter.order
                        trajectory.position = lowpass(torch.from_numpy(trajectory.position), rate_hz, cut, order, dim=0).numpy()
                        trajectory.quaternion = smooth_quaternions(torch.from_numpy(trajectory.quaternion),
                                                                   torch.ones(len(t), dtype=torch.bool), rate_hz, cut, order).numpy()
                    trajectories[hand] = trajectory
                _print_report(f"simulated {motion} {hands}H {label}", check_feasibility(trajectories, config))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--simulated", action="store_true", help="verdicts on the simulator's ground truth")
    parser.add_argument("outputs", nargs="*")
    args = parser.parse_args(argv)
    config = load_robot_config()
    print(machine())
    trajectory = synthetic(args.samples)
    report = check_feasibility({"right": trajectory}, config)
    warm = report.arms["right"].summary()
    arm = Arm(config, config.bases.single.matrix)
    from handtraj.tensorpipe.robot.arm_check import tcp_targets

    targets = tcp_targets(trajectory, config)
    started = time.perf_counter()
    cold_ok = 0
    for target in targets:  # reference: every sample from scratch (global search)
        cold_ok += arm.ik(target[None]).status[0] == 0
    cold = (time.perf_counter() - started) / len(targets)
    print(f"synthetic {args.samples} samples: verdict feasible={warm['feasible']} "
          f"after_time_scaling={warm['feasible_after_time_scaling']}; IK warm {1000 * warm['ik_seconds_per_sample']:.3f} "
          f"ms/sample, cold {1000 * cold:.3f} ms/sample ({cold_ok} solved), ratio cold/warm "
          f"{cold / warm['ik_seconds_per_sample']:.1f}")
    for out in args.outputs:
        _print_report(str(out), check_feasibility(out, config))
    if args.simulated:
        simulated(config)

if __name__ == "__main__":
    main()
