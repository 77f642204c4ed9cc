"""Kernel against plain per-frame loop, and against a plain ``torch`` copy of the same bytes, at 100k frames.

Two kernels, both on ``--frames`` frames x 2 hands x 21 keypoints (default 100k), CPU times
(``time.process_time``, one torch thread: other processes on a shared machine do not inflate
them) or ``--clock wall`` (use it with ``--device cuda``):

* **exact ITP** (``kernels.itp.lift_hands``, ``mode="exact"``) in chunks of ``--chunk`` frames
  (default the pipeline's ``batch_frames``: larger chunks make temporaries the allocator maps
  fresh from the kernel on every call, page faults included),
  against ``tests/itp_reference.reference_exact`` (plain Python, one hand at a time) on
  ``--loop-frames`` frames;
* **the fit's energy**: the sum of ``kernels.handfit``'s terms as the fit evaluates it in every
  L-BFGS step (reprojection, depth mixture, bones and palm spans, joint angles, flexion,
  acceleration on the real clock), forward and forward + backward, against a plain per-frame,
  per-hand Python loop of the same formulas below (forward), on ``--loop-frames`` frames. The
  loop's total is checked against the kernel's on those frames. The energy runs in chunks of
  ``--energy-chunk`` frames (default: the fit's ``chunk_frames``, as the fit evaluates it; 0 =
  one call over all frames, whose temporaries of hundreds of MB then dominate).

The bandwidth reference is ``dst.copy_(src)`` of a buffer as large as the kernel's inputs plus
outputs: a kernel near it is bounded by memory bandwidth, not by its arithmetic.

``--baseline-tree DIR`` also times ``DIR/kernels/itp.py`` (e.g. a ``git worktree add --detach`` of
an earlier commit; it is imported in place of this tree's module, its own imports resolve to this
tree) on the same chunks, each chunk run by both in turn, and checks that both give the same
points, masks and sources bit for bit (else the largest point difference).

    .venv/bin/python scripts/bench_kernel_ratios.py
    .venv/bin/python scripts/bench_kernel_ratios.py --frames 1000000 --device cuda --clock wall
    .venv/bin/python scripts/bench_kernel_ratios.py --only itp --profile 12
    .venv/bin/python scripts/bench_kernel_ratios.py --only itp --baseline-tree /tmp/base
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "scripts"))

from itp_reference import reference_exact  # noqa: E402

from handtraj.kernels import handfit  # noqa: E402
from handtraj.kernels.hand_model import NUM_KEYPOINTS, PARENT  # noqa: E402
from handtraj.kernels.itp import lift_hands  # noqa: E402
from handtraj.tensorpipe.config import load_processing_config  # noqa: E402
from handtraj.tensorpipe.hand import angle_limits_tensor, bone_lengths_tensor  # noqa: E402
from handtraj.tensorpipe.machine import describe_machine  # noqa: E402

clock = time.process_time


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(function, device, repeat: int = 1) -> float:
    sync(device)
    start = clock()
    for _ in range(repeat):
        function()
    sync(device)
    return (clock() - start) / repeat


def copy_seconds(nbytes: int, device: torch.device, repeat: int = 5) -> float:
    """Seconds of one ``dst.copy_(src)`` of ``nbytes`` bytes (the bandwidth reference)."""
    src = torch.ones(max(1, nbytes // 8), dtype=torch.float64, device=device)
    dst = torch.empty_like(src)
    dst.copy_(src)  # first touch of the pages outside the timing
    return timed(lambda: dst.copy_(src), device, repeat)


# ---------------------------------------------------------------------------- exact ITP
def load_baseline_itp(tree: Path):
    """``tree``'s ``kernels/itp.py`` as a module of this package (its relative imports resolve here)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("handtraj.kernels._baseline_itp", tree / "kernels" / "itp.py")
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "handtraj.kernels"
    spec.loader.exec_module(module)
    return module


def bench_itp(args, device, dtype) -> dict:
    from bench_kernels import CAMERA, frame_batch, make_pool

    config = load_processing_config()
    itp = config.itp
    lengths, limits = bone_lengths_tensor(config.hand), angle_limits_tensor(config.hand)
    margin = math.radians(itp.angle_margin_deg) if hasattr(itp, "angle_margin_deg") else 0.0
    pool_uv, pool_points = make_pool(512, 0, config)
    rng = torch.Generator().manual_seed(0)
    baseline = load_baseline_itp(args.baseline_tree) if args.baseline_tree else None
    kernel = baseline_s = 0.0
    nbytes = 0
    identical, max_difference = True, 0.0
    for index, start in enumerate(range(0, args.frames, args.chunk)):
        count = min(args.chunk, args.frames - start)
        uv, depth = frame_batch(pool_uv, pool_points, start, count, device, dtype, rng)
        confidence = torch.ones_like(depth)
        inputs = (uv, depth, confidence, CAMERA, lengths.to(device, dtype), limits.to(device, dtype))
        options = dict(mode="exact", angle_margin_rad=margin, min_confidence=itp.min_confidence,
                       depth_agreement_m=itp.depth_agreement_m)
        runs = [("current", lift_hands)] + ([("baseline", baseline.lift_hands)] if baseline else [])
        for name, function in runs if index % 2 == 0 else runs[::-1]:  # alternate who runs first
            sync(device)
            tick = clock()
            out = function(*inputs, **options)
            sync(device)
            if name == "current":
                kernel += clock() - tick
                result = out
            else:
                baseline_s += clock() - tick
                other = out
        if baseline:
            same = (torch.equal(result.valid, other.valid) and torch.equal(result.source, other.source)
                    and torch.equal(torch.isnan(result.points), torch.isnan(other.points))
                    and torch.equal(torch.nan_to_num(result.points), torch.nan_to_num(other.points)))
            identical &= same
            if not same:
                difference = (torch.nan_to_num(result.points) - torch.nan_to_num(other.points)).abs().max().item()
                max_difference = max(max_difference, difference)
        nbytes += sum(t.numel() * t.element_size() for t in (uv, depth, confidence, result.points))
    camera = (CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy)
    hands = [(pool_uv[i % len(pool_uv)].tolist(), pool_points[i % len(pool_uv), :, 2].tolist())
             for i in range(2 * args.loop_frames)]
    lengths_list, limits_list = lengths.tolist(), limits.tolist()
    tick = clock()
    for uv, z in hands:
        reference_exact(uv, z, [1.0] * 21, camera, lengths_list, limits_list, margin=margin, agreement=itp.depth_agreement_m)
    loop = (clock() - tick) / args.loop_frames * args.frames
    report = {"kernel_s": kernel, "loop_s": loop, "copy_s": copy_seconds(nbytes, device), "bytes": nbytes}
    if baseline:
        report["baseline"] = {"kernel_s": baseline_s, "identical": identical, "max_difference": max_difference}
    return report


def profile_itp(args, device, dtype, rows: int) -> None:
    """torch.profiler of one ITP call on ``--chunk`` frames (ops by own CPU time, with shapes), and
    what one pass over a ``(5, 2 * chunk)`` chain-step array costs per element for the op kinds
    the solve is made of: what bounds the kernel."""
    from torch.profiler import ProfilerActivity, profile

    from bench_kernels import CAMERA, frame_batch, make_pool

    config = load_processing_config()
    itp = config.itp
    lengths, limits = bone_lengths_tensor(config.hand).to(device, dtype), angle_limits_tensor(config.hand).to(device, dtype)
    pool_uv, pool_points = make_pool(512, 0, config)
    uv, depth = frame_batch(pool_uv, pool_points, 0, args.chunk, device, dtype, torch.Generator().manual_seed(0))
    confidence = torch.ones_like(depth)
    call = lambda: lift_hands(uv, depth, confidence, CAMERA, lengths, limits, mode="exact",  # noqa: E731
                              angle_margin_rad=math.radians(itp.angle_margin_deg), min_confidence=itp.min_confidence,
                              depth_agreement_m=itp.depth_agreement_m)
    call()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        call()
    events = prof.key_averages(group_by_input_shape=True)
    total = sum(e.self_cpu_time_total for e in events)
    print(f"\nprofile of one exact ITP call on {args.chunk} frames: {len(events)} op kinds, "
          f"{sum(e.count for e in events)} op calls, {total / 1e3:.1f} ms own CPU time under the profiler")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:rows]:
        print(f"  {e.key:22s} x{e.count:<4d} {e.self_cpu_time_total / 1e3:7.2f} ms ({100 * e.self_cpu_time_total / total:4.1f}%)  "
              f"{str(e.input_shapes)[:60]}")
    n = 5 * 2 * args.chunk
    a = torch.rand(5, 2 * args.chunk, dtype=dtype, device=device)
    b = torch.rand_like(a)
    random_mask, constant_mask = a > 0.5, torch.ones_like(a, dtype=torch.bool)
    kinds = {"mul": lambda: a * b, "where, random mask": lambda: torch.where(random_mask, a, b),
             "where, constant mask": lambda: torch.where(constant_mask, a, b), "sqrt": lambda: torch.sqrt(a),
             "atan2": lambda: torch.atan2(a, b), "copy": lambda: b.copy_(a)}
    print(f"one pass over a (5, {2 * args.chunk}) chain-step array, ns per element:")
    print("  " + ", ".join(f"{name} {timed(f, device, 50) / n * 1e9:.2f}" for name, f in kinds.items()))
    import resource

    print("page faults and system time per 100k frames by chunk size (getrusage):")
    big_uv, big_depth = frame_batch(pool_uv, pool_points, 0, 10_000, device, dtype, torch.Generator().manual_seed(1))
    for chunk in sorted({500, 2048, args.chunk, 5000, 10_000}):
        uv, depth = big_uv[:chunk], big_depth[:chunk]
        confidence = torch.ones_like(depth)
        call()
        repeat = max(1, 40_000 // chunk)
        before, tick = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
        for _ in range(repeat):
            lift_hands(uv, depth, confidence, CAMERA, lengths, limits, mode="exact",
                       angle_margin_rad=math.radians(itp.angle_margin_deg), min_confidence=itp.min_confidence,
                       depth_agreement_m=itp.depth_agreement_m)
        after, seconds = resource.getrusage(resource.RUSAGE_SELF), (time.process_time() - tick) / repeat
        scale = 1e5 / chunk / repeat
        print(f"  chunks of {chunk:5d}: {seconds / chunk * 1e5:.3f} s per 100k frames, "
              f"{(after.ru_minflt - before.ru_minflt) * scale:7.0f} minor faults, "
              f"{(after.ru_stime - before.ru_stime) * scale:.3f} s system time")


# ---------------------------------------------------------------------------- the fit's energy
def energy_inputs(frames: int, device, dtype, seed: int = 0) -> dict:
    """A fit problem of ``frames`` x 2 hands: rays, depth units, observations, lengths (synthetic hands)."""
    from bench_kernels import CAMERA, make_pool

    config = load_processing_config()
    pool_uv, pool_points = make_pool(256, seed, config)
    rng = np.random.default_rng(seed)
    index = (np.arange(2 * frames) % len(pool_uv)).reshape(frames, 2)
    points = torch.tensor(pool_points[index], dtype=dtype, device=device)  # (F, 2, 21, 3) metres
    focal = torch.tensor([CAMERA.fx, CAMERA.fy], dtype=dtype, device=device)
    rays = points[..., :2] / points[..., 2:] * focal  # normalised coordinates in pixel units
    observed = rays + torch.tensor(rng.normal(0, 1.0, rays.shape), dtype=dtype, device=device)
    weight = torch.tensor(rng.uniform(0.2, 1.0, rays.shape[:-1]), dtype=dtype, device=device)
    has_depth = torch.tensor(rng.uniform(size=rays.shape[:-1]) < 0.7, device=device)
    measured = points[..., 2] + torch.tensor(rng.normal(0, 0.01, rays.shape[:-1]), dtype=dtype, device=device)
    z_unit = 1.0 / float(CAMERA.fx)
    timestamps = torch.tensor(np.cumsum(rng.uniform(0.05, 0.09, frames)), dtype=torch.float64, device=device)
    bones = bone_lengths_tensor(config.hand).to(device, dtype)
    lengths = handfit.edge_lengths_from_bones(bones, handfit.table_palm_spans(bones)).expand(2, -1).clone()
    return {
        "rays": rays, "depth_units": points[..., 2] / z_unit, "observed": observed, "weight": weight,
        "has_depth": has_depth, "measured": torch.where(has_depth, measured, 0.0), "z_unit": z_unit, "focal": focal,
        "timestamps": timestamps, "lengths": lengths, "limits": angle_limits_tensor(config.hand).to(device, dtype),
        "handedness": torch.tensor([-1.0, 1.0], dtype=dtype, device=device),
        "active": torch.ones(frames, 2, dtype=torch.bool, device=device),
    }


def kernel_energy(x: dict, rays: torch.Tensor, depth_units: torch.Tensor, w: handfit.FitWeights) -> torch.Tensor:
    """The fit's energy as one batched expression of ``kernels.handfit``'s terms."""
    z = depth_units * x["z_unit"]
    points = torch.cat((rays / x["focal"] * z.unsqueeze(-1), z.unsqueeze(-1)), dim=-1)
    total = handfit.reprojection_energy(rays, x["observed"], x["weight"], w.pixel_sigma_px).sum()
    total = total + handfit.depth_energy(z, x["measured"], x["has_depth"], w.depth_sigma_m, w.occluder_sigmas,
                                         w.background_sigmas).sum()
    total = total + handfit.edge_energy(points, x["lengths"], w.bone_sigma_m).sum()
    total = total + handfit.angle_energy(points, x["limits"], w.angle_sigma_rad).sum()
    total = total + handfit.flexion_energy(points, x["handedness"], w.hyperextension_rad, w.angle_sigma_rad).sum()
    total = total + handfit.acceleration_energy(points, x["timestamps"], x["active"], w.acceleration_sigma_m_s2).sum()
    return total


def loop_energy(x: dict, frames: int, w: handfit.FitWeights) -> float:
    """The same energy, frame by frame and hand by hand in plain Python floats."""
    rays, units = x["rays"][:frames].tolist(), x["depth_units"][:frames].tolist()
    observed, weight = x["observed"][:frames].tolist(), x["weight"][:frames].tolist()
    has_depth, measured = x["has_depth"][:frames].tolist(), x["measured"][:frames].tolist()
    lengths, limits, handedness = x["lengths"].tolist(), x["limits"].tolist(), x["handedness"].tolist()
    t = x["timestamps"][:frames].tolist()
    fx, fy = x["focal"].tolist()
    z_unit = x["z_unit"]
    sub = lambda a, b: [a[0] - b[0], a[1] - b[1], a[2] - b[2]]  # noqa: E731
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]  # noqa: E731
    cross = lambda a, b: [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]  # noqa: E731
    sin_hyper, sin_rest, sin_rest_sigma = (math.sin(w.hyperextension_rad), math.sin(handfit.REST_FLEXION_RAD),
                                           math.sin(handfit.REST_SIGMA_RAD))
    total = 0.0
    all_points = []
    for f in range(frames):
        frame_points = []
        for h in range(2):
            p = []
            for j in range(NUM_KEYPOINTS):
                z = units[f][h][j] * z_unit
                (rx, ry), (ox, oy) = rays[f][h][j], observed[f][h][j]
                p.append([rx / fx * z, ry / fy * z, z])
                total += weight[f][h][j] * math.log1p(0.5 * ((rx - ox) ** 2 + (ry - oy) ** 2) / w.pixel_sigma_px ** 2)
                if has_depth[f][h][j]:
                    r = (z - measured[f][h][j]) / w.depth_sigma_m
                    k = w.occluder_sigmas if r > 0 else w.background_sigmas
                    eps = math.exp(-0.5 * k * k)
                    total += -math.log(math.exp(-0.5 * r * r) + eps) + math.log1p(eps)
            for e, (a, b) in enumerate(handfit.EDGES):
                distance = math.sqrt(dot(sub(p[a], p[b]), sub(p[a], p[b])) + 1e-12)
                total += 0.5 * ((distance - lengths[h][e]) / w.bone_sigma_m) ** 2
            for j in handfit.ANGLE_JOINTS:
                previous, link = sub(p[PARENT[j]], p[PARENT[PARENT[j]]]), sub(p[j], p[PARENT[j]])
                c = cross(previous, link)
                theta = math.atan2(math.sqrt(dot(c, c) + 1e-14), dot(previous, link))
                low, high = limits[j]
                low, high = (-math.inf if math.isnan(low) else low), (math.inf if math.isnan(high) else high)
                excess = max(theta - high, 0.0) + max(low - theta, 0.0)
                total += 0.5 * (excess / w.angle_sigma_rad) ** 2
            normal = cross(sub(p[5], p[0]), sub(p[17], p[0]))
            scale = handedness[h] / math.sqrt(dot(normal, normal) + 1e-12)
            normal = [n * scale for n in normal]
            for j in handfit.FLEXION_JOINTS:
                previous, link = sub(p[PARENT[j]], p[PARENT[PARENT[j]]]), sub(p[j], p[PARENT[j]])
                norm = math.sqrt(dot(previous, previous) + 1e-12)
                along = [v / norm for v in previous]
                k = dot(link, along)
                across = [link[i] - k * along[i] for i in range(3)]
                bend = dot(across, normal) / math.sqrt(dot(link, link) + 1e-12)
                excess = max(-bend - sin_hyper, 0.0)
                rest = (bend - sin_rest) / sin_rest_sigma
                total += 0.5 * (excess / math.sin(w.angle_sigma_rad)) ** 2 + 0.5 * rest ** 2
            frame_points.append(p)
        all_points.append(frame_points)
        if f >= 2:  # acceleration centred on frame f - 1
            dt0, dt1 = t[f - 1] - t[f - 2], t[f] - t[f - 1]
            for h in range(2):
                for j in range(NUM_KEYPOINTS):
                    p0, p1, p2 = all_points[f - 2][h][j], all_points[f - 1][h][j], all_points[f][h][j]
                    acc = [2 * ((p2[i] - p1[i]) / dt1 - (p1[i] - p0[i]) / dt0) / (dt0 + dt1) for i in range(3)]
                    total += math.log1p(0.5 * dot(acc, acc) / w.acceleration_sigma_m_s2 ** 2)
    return total


def frames_slice(x: dict, start: int, stop: int, frames: int) -> dict:
    return {k: (v[start:stop] if isinstance(v, torch.Tensor) and v.dim() and v.shape[0] == frames else v)
            for k, v in x.items()}


def bench_energy(args, device, dtype) -> dict:
    w = handfit.FitWeights()
    x = energy_inputs(args.frames, device, dtype)
    nbytes = sum(v.numel() * v.element_size() for v in x.values() if isinstance(v, torch.Tensor))
    # as the fit evaluates it: chunks of FitWeights.chunk_frames (the acceleration term within each)
    step = args.energy_chunk or args.frames
    chunks = [frames_slice(x, a, min(a + step, args.frames), args.frames) for a in range(0, args.frames, step)]

    def forward():
        for c in chunks:
            kernel_energy(c, c["rays"], c["depth_units"], w)

    def forward_backward():
        for c in chunks:
            rays = c["rays"].clone().requires_grad_(True)
            units = c["depth_units"].clone().requires_grad_(True)
            kernel_energy(c, rays, units, w).backward()

    forward_s = timed(forward, device, repeat=3)
    both = timed(forward_backward, device, repeat=3)
    small = frames_slice(x, 0, args.loop_frames, args.frames)
    check = float(kernel_energy(small, small["rays"], small["depth_units"], w))
    tick = clock()
    reference = loop_energy(x, args.loop_frames, w)
    loop = (clock() - tick) / args.loop_frames * args.frames
    return {"kernel_s": forward_s, "kernel_grad_s": both, "loop_s": loop, "copy_s": copy_seconds(nbytes, device),
            "bytes": nbytes, "check": (check, reference)}


def main() -> None:
    global clock
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--chunk", type=int, default=load_processing_config().batch_frames,
                        help="ITP frames per kernel call (default: the pipeline's batch_frames)")
    parser.add_argument("--loop-frames", type=int, default=300, help="frames the loop references run on")
    parser.add_argument("--energy-chunk", type=int, default=handfit.FitWeights().chunk_frames,
                        help="frames per energy evaluation (the fit's chunk_frames; 0 = all at once)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clock", default="cpu", choices=("cpu", "wall"))
    parser.add_argument("--only", default=None, choices=("itp", "energy"), help="run one of the two kernels")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="also profile one ITP call (the N ops with the most own time) and time its op kinds")
    parser.add_argument("--baseline-tree", type=Path, default=None, metavar="DIR",
                        help="also time DIR/kernels/itp.py on the same chunks and compare its outputs")
    args = parser.parse_args()
    if args.clock == "wall":
        clock = time.perf_counter
    torch.set_num_threads(args.threads)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    print(f"machine: {describe_machine()}; load average {os.getloadavg()[0]:.1f} (shared machine)")
    print(f"{args.frames} frames x 2 hands, {args.device} {args.dtype}, {args.threads} thread(s), {args.clock} clock; "
          f"loops on {args.loop_frames} frames, scaled to {args.frames}; energy in chunks of "
          f"{args.energy_chunk or args.frames} frames, ITP in chunks of {args.chunk}")
    print(f"{'kernel':24s} {'kernel s':>9s} {'loop s':>9s} {'loop/kernel':>12s} {'copy s':>9s} {'kernel/copy':>12s} {'MB':>7s}")
    rows = []
    if args.only in (None, "itp"):
        itp = bench_itp(args, device, dtype)
        rows.append(("exact ITP", itp["kernel_s"], itp))
    if args.only in (None, "energy"):
        energy = bench_energy(args, device, dtype)
        rows += [("fit energy (forward)", energy["kernel_s"], energy),
                 ("fit energy + gradient", energy["kernel_grad_s"], energy)]
    for name, seconds, data in rows:
        print(f"{name:24s} {seconds:9.3f} {data['loop_s']:9.1f} {data['loop_s'] / seconds:12.0f} "
              f"{data['copy_s']:9.4f} {seconds / data['copy_s']:12.1f} {data['bytes'] / 1e6:7.0f}")
    if args.only in (None, "itp") and "baseline" in itp:
        base = itp["baseline"]
        seconds = base["kernel_s"]
        print(f"{'exact ITP, baseline tree':24s} {seconds:9.3f} {itp['loop_s']:9.1f} {itp['loop_s'] / seconds:12.0f} "
              f"{itp['copy_s']:9.4f} {seconds / itp['copy_s']:12.1f} {itp['bytes'] / 1e6:7.0f}")
        outputs = ("bit-identical" if base["identical"]
                   else f"differ, largest point difference {base['max_difference']:.3g} m")
        print(f"baseline tree {args.baseline_tree}: {seconds / itp['kernel_s']:.2f}x the current kernel's time; "
              f"outputs {outputs}")
    if args.profile:
        profile_itp(args, device, dtype, args.profile)
    if args.only == "itp":
        return
    kernel_total, loop_total = energy["check"]
    print(f"energy check on the loop's frames: kernel {kernel_total:.6f}, loop {loop_total:.6f} "
          f"(relative difference {abs(kernel_total - loop_total) / abs(loop_total):.1e}, {kernel_total!r} vs {loop_total!r})")


if __name__ == "__main__":
    main()
