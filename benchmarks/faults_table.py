"""The faults table: each mission flown through the SITL's faulty link, lockstep, seeded.

`python benchmarks/faults_table.py` prints the Markdown table the README shows; the test
suite (tests/test_faults.py) flies the same rows and checks them.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

MISSIONS = ("paper_path_following", "paper_obstacle")
FAULTS = (
    "none",
    "loss=0.1",
    "loss=0.3",
    "delay_ms=50",
    "delay_ms=200",
    "loss=0.3,delay_ms=50",
    "duplicate=0.2",
    "reorder=0.2",
    "corrupt=0.05",
)


@dataclass
class Row:
    mission: str
    faults: str
    returncode: int
    metrics: dict[str, Any]
    failsafe: bool
    link_warning: bool


def fly(mission: str, faults: str) -> Row:
    cmd = [
        sys.executable,
        "-m",
        "vfmav.cli",
        "demo",
        str(ROOT / "configs" / f"{mission}.yaml"),
        "--lockstep",
        "--json",
        "--set",
        "service.after_failsafe=abort",
    ]
    if faults != "none":
        cmd += ["--link-faults", faults]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    ok = r.returncode in (0, 3, 4)  # 3: aborted after a fail-safe stop; 4: not as commanded
    metrics = json.loads(r.stdout) if ok and r.stdout.strip() else {}
    warned = "LINK QUALITY" in r.stderr or "LOOP DELAY" in r.stderr
    return Row(mission, faults, r.returncode, metrics, "stop setpoint sent" in r.stderr, warned)


def markdown(rows: list[Row]) -> str:
    lines = [
        "| mission | link faults | flown (s) | max cross-track (m) | RMS (m) | collisions | "
        "min clearance (m) | link warning | fail-safe stop |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        m = r.metrics
        clearance = m.get("min_obstacle_clearance_m")
        lines.append(
            f"| {r.mission} | {r.faults} | {m.get('duration_s', float('nan')):.0f} | "
            f"{m.get('max_cross_track_m', float('nan')):.2f} | "
            f"{m.get('rms_cross_track_m', float('nan')):.2f} | {m.get('collisions', '-')} | "
            f"{'-' if clearance is None else f'{clearance:.1f}'} | "
            f"{'yes' if r.link_warning else 'no'} | {'yes' if r.failsafe else 'no'} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown([fly(m, f) for m in MISSIONS for f in FAULTS]))
