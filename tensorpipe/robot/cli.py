"""``tensorpipe robot OUT``: can a KUKA LBR iiwa 14 follow the processed trajectories?"""

from __future__ import annotations

import json
from pathlib import Path

import click

from handtraj.tensorpipe.config import ConfigError
from handtraj.tensorpipe.output_guard import OutputFolder, OutputGuardError
from handtraj.tensorpipe.process.outputs import OutputError, read_trajectories

from .config import ARMS, JOINT_NAMES, load_robot_config
from .export import EXPORTS, export_report, feasible_segments, refused_hands
from .feasibility import FeasibilityError, check_feasibility


#: failures that depend on where the demonstration sits relative to the arms' bases
PLACEABLE = ("unreachable", "joint_limit", "singularity", "jump")


def _describe(report) -> list[str]:
    lines = []
    stuck = []  # hands that time scaling cannot save and a placement might
    for hand, check in report.arms.items():
        s = check.summary()
        if not s["feasible_after_time_scaling"] and any(s["counts"].get(reason) for reason in PLACEABLE):
            stuck.append(hand)
        verdict = "FEASIBLE" if s["feasible"] else (
            "feasible after time scaling" if s["feasible_after_time_scaling"] else "NOT feasible")
        lines.append(f"{hand} hand: {verdict}: {s['ok']}/{s['checked']} samples ok "
                     f"(IK {1000 * s['ik_seconds_per_sample']:.2f} ms/sample)")
        if s["max_target_angular_speed_deg_s"] is not None:
            lines.append(f"  target: turns up to {s['max_target_angular_speed_deg_s']:.0f} deg/s "
                         f"(t {s['t_max_target_angular_speed_s']:.2f} s), moves up to {s['max_target_speed_m_s']:.2f} m/s")
        bad = {k: v for k, v in s["counts"].items() if v}
        if bad:
            lines.append("  failing samples: " + ", ".join(f"{k} {v}" for k, v in bad.items()))
        for seg in s["segments"][:8]:
            lines.append(f"  {seg['reason']:<12} t {seg['t_start']:.2f}-{seg['t_end']:.2f} s ({seg['samples']} samples)")
        if len(s["segments"]) > 8:
            lines.append(f"  ... {len(s['segments']) - 8} more segments in feasibility.json")
        if s["scaled_duration_s"] is not None:
            state = "succeeded" if s["time_scaling_succeeded"] else "did not reach the limits"
            lines.append(f"  time scaling ({s['time_scaling_method']}) {state}: "
                         f"{s['duration_s']:.2f} s -> {s['scaled_duration_s']:.2f} s")
            if s.get("time_scaling_method_note"):
                lines.append(f"  note: {s['time_scaling_method_note']}")
    if report.collision is not None:
        c = report.collision
        if c.get("checked"):
            clearance = c["min_clearance_m"]
            text = "n/a" if clearance is None else f"{clearance * 1000:.0f} mm"
            lines.append(f"arm-arm collisions ({len(c['segments'])} segments), min clearance {text}; {c['model']}")
        else:
            lines.append(c["model"])
    if report.placement is not None:
        p = report.placement
        found = f"offset {p['offset_m']} m" if p["found"] else f"no feasible translation found, {p['stopped']}"
        lines.append(f"placement: {found} ({p['candidates_screened']} candidates, {p['seconds']:.1f} s)")
    elif stuck:
        lines.append(f"hint: {', '.join(stuck)} fails on reach or joint ranges; `--place` searches a translation "
                     "of the demonstration relative to the bases that the arms can follow")
    return lines


@click.command(name="robot", help="Check whether a KUKA LBR iiwa 14 can follow the trajectories; export them.")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--arm", type=click.Choice(ARMS), default="iiwa14", show_default=True, help="Robot model.")
@click.option("--config", "config_path", type=click.Path(path_type=Path), help="Robot settings YAML laid over configs/robot_iiwa14.yaml.")
@click.option("--base", "base_file", type=click.Path(path_type=Path), help="YAML with the base poses (frame, left, right, single).")
@click.option("--tcp", "tcp_file", type=click.Path(path_type=Path), help="YAML with the tool (name, xyz_m, rpy_deg, hand_to_tool_rpy_deg).")
@click.option("--export", "exports", type=click.Choice(EXPORTS), multiple=True, help="Export format (repeatable).")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), help="Where to write (default OUT/robot).")
@click.option("--place/--no-place", default=None, help="Search a translation of the demonstration that makes it feasible.")
@click.option("--allow-infeasible", is_flag=True,
              help="Export a hand whose verdict is NOT feasible too (only its segments that passed, the verdict in each file).")
@click.option("--joint-names", type=click.Choice(sorted(JOINT_NAMES)), default=None,
              help="Joint names in the exports: joint_a (joint_a1..a7, ROS-Industrial; default) or iiwa_joint (iiwa_joint_1..7).")
@click.option("--force", is_flag=True, help="Replace the files a previous robot run wrote (never other files).")
def robot(out: Path, arm: str, config_path, base_file, tcp_file, exports, out_dir, place, allow_infeasible,
          joint_names, force: bool = False) -> None:
    overrides = {"arm": {"model": arm}}
    if joint_names:
        overrides["export"] = {"joint_names": joint_names}
    try:
        config = load_robot_config(config_path, base_file=base_file, tcp_file=tcp_file, overrides=overrides)
        trajectories = read_trajectories(out, lenient=True)  # a damaged row is left out, and named
    except (ConfigError, OutputError) as exc:
        raise click.ClickException(str(exc)) from None
    for trajectory in trajectories.values():
        if trajectory.bad_rows:
            click.echo(f"warning: trajectory_{trajectory.hand}.csv rows {trajectory.bad_rows[:10]} unreadable, skipped", err=True)
    samples = ", ".join(f"{h} {int(tr.valid.sum())}" for h, tr in trajectories.items())
    click.echo(f"checking {samples} valid samples against the {arm} (inverse kinematics per sample) ...", err=True)
    try:
        report = check_feasibility(trajectories, config, place=place, progress=True)
    except FeasibilityError as exc:
        raise click.ClickException(f"{out}: {exc}") from None
    except ImportError as exc:
        raise click.ClickException(str(exc)) from None
    out_dir = out_dir or out / "robot"

    try:  # owned and written as a whole: never into a session, never over a file robot did not write
        with OutputFolder(out_dir, "robot", force=force, source=out).staged() as stage:
            (stage / "feasibility.json").write_text(json.dumps(report.to_json(), indent=1), encoding="utf-8")
            files = ([out_dir / f.relative_to(stage) for f in export_report(report, trajectories, stage, exports,
                                                                           allow_infeasible)] if exports else [])
    except OutputGuardError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"cannot write to {out_dir}: {exc}") from None
    for line in _describe(report):
        click.echo(line)
    click.echo(f"wrote {out_dir / 'feasibility.json'}" + "".join(f", {f.name}" for f in files))
    if exports:
        for hand, check in report.arms.items():
            pieces = feasible_segments(check)
            if len(pieces) > 1:
                click.echo(f"{hand}: exported as {len(pieces)} separate segments (segments_{hand}.json); "
                           "never join them: the samples between did not pass")
        refused = refused_hands(report, allow_infeasible)
        if refused:
            raise click.ClickException(
                f"{', '.join(refused)} hand: verdict NOT feasible, nothing exported for it "
                "(--allow-infeasible exports the segments that passed, with the verdict in each file)")
