"""The rover table: the eq. 20 path at rover scale through the ardupilot-rover inner loops.

`python benchmarks/rover_table.py` (`make rover`) flies configs/rover_path_following.yaml with
`vfmav demo --lockstep` for each method and prints the Markdown table the README shows: peak
and RMS cross-track from the telemetry the service received, mean speed and the largest
speed error in steady tracking (10-85 s). tests/test_rover.py checks the VF, paper-form and
NLGL rows.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "configs" / "rover_path_following.yaml"
PAPER_GAINS = ("guidance.k=0.1", "guidance.c=2*sqrt(0.1)", "guidance.feedforward=paper")
IDEAL = ("vehicle.preset=ideal", "vehicle.estimate.heading_bias_rad=0")

ROWS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("VF, autopilot form (the mission: k 1.5, course, speed channel, lead)", (), "vf"),
    ("VF, autopilot form, k 0.4", ("guidance.k=0.4", "guidance.c=2*sqrt(0.4)"), "vf"),
    ("VF, paper form, the mission's gains (k 1.5)", ("guidance.form=paper",), "vf"),
    ("VF, paper form, the paper's gains (k 0.1)", ("guidance.form=paper", *PAPER_GAINS), "vf"),
    ("NLGL, L1 = 15 m", ("guidance.nlgl.l1_m=15",), "nlgl"),
    ("NLGL, L1 = 30 m", ("guidance.nlgl.l1_m=30",), "nlgl"),
    (
        "ideal vehicle, no bias: VF paper form, k 0.1",
        (*IDEAL, "guidance.form=paper", *PAPER_GAINS),
        "vf",
    ),
)


def fly(overrides: tuple[str, ...], law: str) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "vfmav.cli", "demo", str(MISSION), "--lockstep", "--json"]
        cmd += ["--law", law, "--out", tmp]
        for o in overrides:
            cmd += ["--set", o]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
        # exit 4 (the run ended off track) is a result here, the rows' point
        if r.returncode not in (0, 4) or not r.stdout.strip():
            raise SystemExit(f"rover_table: {' '.join(overrides)}: {r.stderr.strip()[-500:]}")
        m = json.loads(r.stdout.strip().splitlines()[-1])
        with (Path(tmp) / f"rover_path_following_{law}.csv").open() as f:
            rows = [(float(x["t_s"]), float(x["speed_m_s"])) for x in csv.DictReader(f)]
    steady = [v for t, v in rows if 10.0 <= t <= 85.0]
    return {
        "max": m["max_cross_track_m"],
        "rms": m["rms_cross_track_m"],
        "mean_speed": sum(steady) / len(steady),
        "speed_err": max(abs(v - 5.0) for v in steady),
    }


def main() -> None:
    print("| method | peak (m) | RMS (m) | mean speed (m/s) | max speed error (m/s) |")
    print("|---|---|---|---|---|")
    for name, overrides, law in ROWS:
        r = fly(overrides, law)
        print(
            f"| {name} | {r['max']:.3f} | {r['rms']:.3f} | {r['mean_speed']:.2f} "
            f"| {r['speed_err']:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
