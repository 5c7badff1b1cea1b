"""An experiment's folder: ``report.md`` (the tables, beside the paper's), ``results.json`` (every
figure), and the images: experiment 1's plots (experiments/plots.py: the paper's Figure 8),
experiment 2's ultrasound frames with the tip circled (its Figure 9)."""

from __future__ import annotations

import gzip
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any


def _cell(value: Any, digits: int = 2) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    if isinstance(value, list):
        return "(" + ", ".join(f"{v:.1f}" for v in value) + ")"
    return str(value)


def write_collaborative(out: Path, run: dict, results: list, episodes: list[dict], summary: dict) -> Path:
    """Experiment 2's report; ``run``: when, against what, complete or why not."""
    data = {"experiment": 2, **run, "summary": summary, "targets": [asdict(r) for r in results], "episodes": episodes}
    (out / "results.json").write_text(json.dumps(data, indent=2))
    lines = ["# Experiment 2: collaborative control with a clinician", ""]
    if not run["complete"]:
        lines += [f"**INCOMPLETE**: {run['stopped_because']}. What was done before is below.", ""]
    lines += [f"- run: {run['started_at']} ({run['seconds']:.0f} s) against {run['url']}"
              f" ({'simulated hardware' if run['simulated'] else 'real hardware'})",
              f"- targets: {len(run['protocol']['targets_x_mm'])} along the phantom's vessel at x = "
              f"{', '.join(f'{x:g}' for x in run['protocol']['targets_x_mm'])} mm; a hand during target "
              f"{'—' if run['protocol']['hand_target'] is None else run['protocol']['hand_target'] + 1}", ""]
    lines += ["## Per target", "",
              "| target | target in {G} (mm) | probe error (mm / °) | insertion (mm, expected) | tip found (score) "
              "| detection error vs truth (mm) | tip to target (mm) | reached | standby | frame |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        standby = sum(1 for e in r.standby_episodes if e["entered"])
        lines.append(f"| {r.index + 1} | {_cell(r.target_mm)} | {_cell(r.probe_error_mm)} / "
                     f"{_cell(r.probe_angle_error_deg)} | {_cell(r.insertion_mm, 1)} "
                     f"({_cell(r.expected_insertion_mm, 1)}) "
                     f"| {_cell(r.found)} ({_cell(r.tip_score)}) | {_cell(r.detection_error_mm)} "
                     f"| {_cell(r.target_error_mm)} | {_cell(r.reached)} | {standby} "
                     f"| {'![](' + r.image + ')' if r.image else '—'} |")
    lines += ["", "## Emergency standby", "",
              "| target | arm | entered | hand / separation at entry (mm) | reaction (s) "
              "| resumed (s after the hand left) |",
              "|---|---|---|---|---|---|"]
    for e in episodes:
        lines.append(f"| {e['target']} | {e['arm']} | {_cell(e['entered'])} | {_cell(e['hand_distance_mm'], 0)} / "
                     f"{_cell(e['separation_mm'], 0)} | {_cell(e['reaction_s'], 3)} "
                     f"| {_cell(e['resumed_after_hand_left_s'])} ({e['resumed_to'] or '—'}) |")
    s = summary
    lines += ["", "## Beside the paper", "",
              "| | the paper (Figure 9, §Experiment 2) | this run |", "|---|---|---|",
              f"| targets | 5, marked with the needle | {s['targets']} |",
              f"| tip found by template matching | in each of the 5 frames | {s['found']} of {s['targets']} |",
              f"| targets reached | all (qualitative) | {s['reached']} of {s['targets']} (tip within "
              f"{run['protocol']['reached_mm']:g} mm of the target) |",
              f"| emergency standby on the hand | both arms, then on | {s['standby_episodes']} episodes, "
              f"{s['resumed']} resumed |",
              f"| probe pose error | not reported | {_stat(s['probe_error_mm'])} mm |",
              f"| tip detection error | not reported | {_stat(s['detection_error_mm'])} mm |", "",
              "The reaction time is the time from the hand crossing the separation distance to the arm's "
              "emergency standby, from the hand's known approach speed and its distance at the transition "
              "(simulated hardware only; none when the hand was already inside an arm's separation distance "
              "when it appeared, as on a loaded host, where that distance grows with the latency). "
              "The detection error is measured against where the simulation's "
              "tip axis crosses the image plane."]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _stat(s: dict | None) -> str:
    if not s:
        return "—"
    return f"mean {s['mean']:.2f}, RMS {s['rms']:.2f}, max {s['max']:.2f} (n = {s['n']})"


def write_magnetic(out: Path, run: dict, results: list, summary: dict, rows: list, box_vertices: list | None,
                   sphere: dict | None) -> Path:
    """Experiment 1's report: per branch and trial, per trajectory (Table 2), and the plots."""
    from . import plots
    from .magnetic import PAPER_TABLE2

    plot_files = _magnetic_plots(out, results, rows, box_vertices, sphere, plots)
    with gzip.open(out / "telemetry.jsonl.gz", "wt") as stream:  # the series behind the plots and Table 2
        for row in rows:
            stream.write(json.dumps(asdict(row)) + "\n")
    data = {"experiment": 1, **run, "summary": summary, "branches": [asdict(r) for r in results],
            "mockup": {"box_vertices_mm": box_vertices, "safety_sphere": sphere}, "plots": plot_files}
    (out / "results.json").write_text(json.dumps(data, indent=2))
    p = run["protocol"]
    lines = ["# Experiment 1: magnetic actuation in the arterial mockup", ""]
    if not run["complete"]:
        lines += [f"**INCOMPLETE**: {run['stopped_because']}. What was done before is below.", ""]
    lines += [f"- run: {run['started_at']} ({run['seconds']:.0f} s) against {run['url']}"
              f" ({'simulated hardware' if run['simulated'] else 'real hardware'})",
              f"- branches at {', '.join(f'{a:g}°' for a in p['branches_deg'])}, taking off "
              f"{', '.join(f'{t:g}' for t in p['takeoffs_mm'])} mm along the aorta; trajectories "
              f"{', '.join(map(str, p['trajectories']))}, {p['trials']} trial(s) each; breathing "
              f"{p['breathing_mm']:g} mm, {p['breathing_period_s']:g} s (trajectory 2 horizontal, 3 vertical)", ""]
    lines += ["## Per branch and trial", "",
              "| traj | trial | branch | angle commanded / achieved / predicted (°) | stand-off (mm) | current (A) "
              "| field planned / at tip (mT) | coil pose error (mm / °) | insertion (mm, error %) | least clearance "
              "to the mockup (mm) | time (s) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r.refused:
            lines.append(f"| {r.trajectory} | {r.trial} | {r.branch} | {r.angle_deg:g} / refused: {r.refused} "
                         f"| | | | | | | {r.seconds:.1f} |")
            continue
        lines.append(f"| {r.trajectory} | {r.trial} | {r.branch} | {r.angle_deg:g} / {_cell(r.achieved_deg)} / "
                     f"{_cell(r.predicted_deg)} | {_cell(r.standoff_mm, 0)} | {_cell(r.current_a)} | "
                     f"{_cell(r.field_mt, 1)} / {_cell(r.field_at_tip_mt, 1)} | {_cell(r.coil_error_mm)} / "
                     f"{_cell(r.coil_angle_error_deg)} | {_cell(r.insertion_mm, 1)} ({_cell(r.insertion_error_pct)}) "
                     f"| {_cell(r.min_clearance_mm, 1)} | {r.seconds:.1f} |")
    lines += ["", "## Per trajectory, beside the paper's Table 2", "",
              "| trajectory | tracking ε_m / ε_σ / ε_RMS (mm), paper | this run | planner ε_m / ε_σ / ε_RMS (mm), "
              "paper | this run | joints ‖q̇_cmd − q̇‖ mean / RMS (rad/s) | tip angle error RMS (°) | coil pose "
              "error RMS (mm) | in branch |", "|---|---|---|---|---|---|---|---|---|"]
    for traj, s in summary["trajectories"].items():
        traj = int(traj)
        pt, pp = PAPER_TABLE2["tracking"].get(traj), PAPER_TABLE2["planner"].get(traj)
        lines.append(f"| {traj} | {_triple(pt)} | {_row(s['tracking_mm'])} | {_triple(pp)} | {_row(s['planner_mm'])} "
                     f"| {_pair(s['joint_velocity_rad_s'])} | {_rms(s['angle_error_deg'])} "
                     f"| {_rms(s['coil_error_mm'])} | {s['in_branch']} of {s['branches']} |")
    lines += ["", " ".join([
        "The paper reports 1–6 A and 20–80 mT, the coil placed without collision at 1.55 mm RMS.",
        "Definitions: *tracking* is the UR10's tool as the cameras track it against its TCP by the encoders,",
        "interpolated to when the tracker's frame arrived (the frames of the trajectory; the cameras' own",
        "latency stays in it, as on the rig); *planner* is the TCP against where the planner's commanded TCP",
        "velocity of the frame before would have taken it (frames while the arm moves); *achieved* is the",
        "simulation's true tip angle (mean over the hold, a whole breath; simulated hardware only;",
        "results.json has its least and largest), *predicted* the daemon's at the measured current;",
        "*least clearance* the UR10's nearest part to the mockup's registered box over the branch's move and",
        "hold (— when no part came within the planner's range of it)."]), ""]
    lines += ["## Plots", ""] + [f"![{name}]({name})" for name in plot_files]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _magnetic_plots(out: Path, results: list, rows: list, box_vertices, sphere, plots) -> list[str]:
    import numpy as np

    files = []
    paths, coils, tips = {}, {}, {}
    moving = [row for row in rows if len(row.label) > 2 and row.label[0] in ("home", "branch")]
    for traj in sorted({row.label[1] for row in moving}):
        trial = min(row.label[2] for row in moving if row.label[1] == traj)
        mine = [row for row in rows if len(row.label) > 2 and row.label[0] in ("home", "branch")
                and row.label[1] == traj and row.label[2] == trial and "ur10" in row.arms
                and row.arms["ur10"]["tcp_mm"] is not None]
        paths[traj] = np.array([row.arms["ur10"]["tcp_mm"] for row in mine]).reshape(-1, 3)
        done = [r for r in results if r.trajectory == traj and r.trial == trial and r.coil_planned_mm]
        coils[traj] = np.array([r.coil_planned_mm for r in done]).reshape(-1, 3)
        tips[traj] = np.array([r.tip_planned_mm for r in done]).reshape(-1, 3)
    if paths:
        files.append(plots.trajectories_3d(out / "figure8-trajectories.png", paths, coils, box_vertices, sphere,
                                             tips).name)
        traj = 2 if 2 in paths else min(paths)
        trial = min(row.label[2] for row in moving if row.label[1] == traj)
        mine = [row for row in rows if len(row.label) > 2 and row.label[1] == traj and row.label[2] == trial
                and "ur10" in row.arms and row.arms["ur10"]["qd"] is not None
                and row.arms["ur10"]["qd_cmd"] is not None]
        if mine:
            t = np.array([row.t for row in mine]) - mine[0].t
            files.append(plots.joint_velocity(
                out / "figure8-joint2.png", t, np.array([row.arms["ur10"]["qd_cmd"][1] for row in mine]),
                np.array([row.arms["ur10"]["qd"][1] for row in mine]),
                f"UR10 joint 2, trajectory {traj}, trial {trial}").name)
    done = [r for r in results if not r.refused]
    if done:
        files.append(plots.tip_angles(out / "tip-angles.png", [r.angle_deg for r in done],
                                      [r.achieved_deg for r in done], [r.predicted_deg for r in done],
                                      [f"{r.trajectory}.{r.trial}.{r.branch}" for r in done]).name)
    return files


def _triple(values: tuple | None) -> str:
    return "—" if values is None else " / ".join(f"{v:.2f}" for v in values)


def _row(s: dict | None) -> str:
    return "—" if not s else f"{s['max']:.2f} / {s['mean']:.2f} / {s['rms']:.2f}"


def _pair(s: dict | None) -> str:
    return "—" if not s else f"{s['mean']:.3f} / {s['rms']:.3f}"


def _rms(s: dict | None) -> str:
    return "—" if not s else f"{s['rms']:.2f}"
