"""An experiment's folder: ``report.md`` (the tables, beside the paper's), ``results.json`` (every
figure), and the images (the ultrasound frames with the tip circled, as the paper's Figure 9)."""

from __future__ import annotations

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
