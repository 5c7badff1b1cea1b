"""``armm-replay FILE``: re-run the planner offline over a recording and report where its commands
differ from the recorded ones (services/rerun.py). The regression check for a planner change:
record a run once, then after the change replay it with the new code (or a changed
configuration: ``--config``, ``--set planner.key=value``).

Exit status: 0 when every compared command agrees within ``--tolerance``, 1 when some differ,
2 when the recording cannot be read or the arguments are wrong.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import yaml
from mcap.exceptions import McapError

from .config import ConfigError, load_config
from .services.rerun import RecordingUnreadable, Rerun, recorded_config, with_overrides

_PART = re.compile(r"^(?P<name>.+)-(?P<n>\d{4})\.mcap$")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="armm-replay", description="Re-run the planner over a recording and report where its commands differ "
        "from the recorded ones.")
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE",
                        help="a recording's file (<name>-0001.mcap: its later files are taken too)")
    parser.add_argument("--config", type=Path, default=None,
                        help="the configuration under test (default: the one recorded in the file)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="change one setting of that configuration, e.g. planner.attraction_speed_mm_s=125")
    parser.add_argument("--arm", action="append", default=None, help="report only this arm (repeatable)")
    parser.add_argument("--tolerance", type=float, default=1e-6,
                        help="largest |Δq̇| of any joint still called the same, rad/s (default 1e-6)")
    parser.add_argument("--json", type=Path, default=None, help="write the full report here")
    parser.add_argument("--stretches", type=int, default=10, help="differing stretches listed per arm (default 10)")
    return parser


def recording_files(given: list[Path]) -> list[Path]:
    """The files given, each with the later files of its recording (rotations), in order, once."""
    out: list[Path] = []
    for path in given:
        match = _PART.match(path.name)
        siblings = [path]
        if match:
            siblings = sorted(p for p in path.parent.glob(f"{match['name']}-[0-9][0-9][0-9][0-9].mcap")
                              if int(_PART.match(p.name)["n"]) >= int(match["n"]))  # type: ignore[index]
        for p in siblings:
            if p not in out:
                out.append(p)
    return out


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {pair!r}: give KEY=VALUE")
        out[key.strip()] = yaml.safe_load(value)
    return out


def _print(report: dict) -> None:
    p = print
    p(f"armm-replay: {len(report['files'])} file(s), {report['recording_s']:.1f} s recorded, re-run in "
      f"{report['seconds']:.1f} s ({report['speed_x_real_time']}× real time); "
      f"same within {report['tolerance_rad_s']:g} rad/s")
    for name, arm in report["arms"].items():
        skipped = ", ".join(f"{why} {n}" for why, n in arm["skipped"].items())
        p(f"  {name}: {arm['cycles']} cycles, {arm['planned']} planned, {arm['compared']} compared; "
          f"{arm['differing']} differ, {arm['qp_mismatches']} QP outcomes differ; "
          f"max |Δq̇| {arm['max_difference_rad_s']:.3g} rad/s"
          + (f" (cycle {arm['max_at_cycle']})" if arm["max_at_cycle"] is not None else "")
          + (f"; warm-up differences {arm['warm_up_differing']}" if arm["warm_up_differing"] else "")
          + (f"; skipped: {skipped}" if skipped else ""))
        for s in arm["stretches"]:
            f = s["first"]
            p(f"    {s['from_s']:9.3f}–{s['to_s']:.3f} s  {s['cycles']:6d} cycles  max {s['max_difference_rad_s']:.3g} "
              f"rad/s  {'/'.join(s['states'])}  first at cycle {f['cycle']}: recorded "
              f"{_joints(f['recorded_qd_rad_s'])} replayed {_joints(f['replayed_qd_rad_s'])}"
              + ("" if f["recorded_qp_ok"] == f["replayed_qp_ok"] else
                 f" (QP ok: recorded {f['recorded_qp_ok']}, replayed {f['replayed_qp_ok']})"))
        if arm["stretches_left_out"]:
            p(f"    … {arm['stretches_left_out']} more stretches (--stretches, --json)")
    p("same: every compared command agrees" if report["differing"] == 0 else
      f"DIFFERENT: {report['differing']} commands differ")


def _joints(values: list[float] | None) -> str:
    return "—" if values is None else "[" + " ".join(f"{v:+.4f}" for v in values) + "]"


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        files = recording_files(args.files)
        missing = [str(p) for p in files if not p.is_file()]
        if missing:
            raise RecordingUnreadable(f"no such file: {', '.join(missing)}")
        recorded = recorded_config(files)
        config = load_config(args.config) if args.config else recorded
        overrides = _overrides(args.set)
        if overrides:
            config = with_overrides(config, overrides)
        missing_arms = sorted(set(recorded.arms) - set(config.arms))
        if missing_arms:
            raise ConfigError(f"the configuration under test has no arm {', '.join(missing_arms)}")
        report = Rerun(files, config, recorded, args.tolerance, args.arm, args.stretches).run()
    except KeyError as error:
        print(f"armm-replay: no setting {error.args[0]} in the configuration", file=sys.stderr)
        return 2
    except (RecordingUnreadable, ConfigError, McapError, ValueError, OSError) as error:
        print(f"armm-replay: {error}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2))
    _print(report)
    return 0 if report["differing"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
