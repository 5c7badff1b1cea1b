"""Experiment 2 in full (five targets, the hand during the second) against ``armm-server`` on
config.yaml's simulated hardware — the run ``armm-experiment 2`` makes, as a bench: its summary
(targets found and reached, probe and detection errors, the standby episodes) and how long it
took, beside the report folder it wrote.

    python -m bench.experiment_collaborative [--control-rate 500|125]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from bench.common import save
from bench.load import ROOT, prepare


def run_experiment(number: int, control_rate: int, extra: list[str] | None = None) -> tuple[int, float, Path]:
    """``armm-experiment NUMBER`` against a fresh ``armm-server`` on config.yaml's simulated
    hardware: its exit status, how long it ran, its report folder."""
    from bench.control_loop import free_port

    tmp = Path(tempfile.mkdtemp(prefix="armm-experiment-"))
    config, tokens = prepare(tmp, control_rate)
    port = free_port()
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port", str(port),
                               "--log-level", "warning"], cwd=ROOT, stdout=subprocess.DEVNULL)
    out = tmp / f"experiment-{number}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/ready", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the daemon was not ready in 90 s")
            time.sleep(0.2)
        started = time.monotonic()
        code = subprocess.run([sys.executable, "-m", "experiments.cli", str(number), "--url",
                               f"http://127.0.0.1:{port}", "--token", tokens["engineer"], "--out", str(out),
                               *(extra or [])], cwd=ROOT, check=False).returncode
        seconds = time.monotonic() - started
    finally:
        daemon.terminate()
        daemon.wait(30)
    return code, seconds, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--control-rate", type=int, default=500, choices=(125, 500))
    args = parser.parse_args()
    code, seconds, out = run_experiment(2, args.control_rate)
    results = json.loads((out / "results.json").read_text())
    figures = {"exit_status": code, "seconds": round(seconds, 1), "report": str(out / "report.md"),
               "complete": results["complete"], "stopped_because": results["stopped_because"],
               "summary": results["summary"], "episodes": results["episodes"],
               "targets": [{k: t[k] for k in ("index", "probe_error_mm", "insertion_mm", "expected_insertion_mm",
                                              "found", "detection_error_mm", "target_error_mm", "reached", "seconds")}
                           for t in results["targets"]]}
    save("experiment_collaborative", figures)


if __name__ == "__main__":
    main()
