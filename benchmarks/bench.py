"""`make bench`: figures for the core, the SITL and the service, measured now and, in the
same run on the same machine, for a baseline commit (``--baseline REV``, by default the
tree before the small-computer work): its own ``benchmarks/bench.py`` is run from a copy of
that commit (``git archive``), and the two are printed side by side with the goals.

Each figure is the median of repeated timings on this machine; nothing here asserts.
``--json`` prints this tree's figures only, as JSON (what a baseline run is asked for).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vfmav import guidance, mission, sim  # noqa: E402
from vfmav.law import Limits, ReferencePoint, VehicleState, VFGains, guide  # noqa: E402
from vfmav.reference import Path as RefPath  # noqa: E402


def per_call_us(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(samples)


def bench_law() -> dict[str, float]:
    state = VehicleState(3.0, -2.0, 0.3, 19.0)
    ref = ReferencePoint(0.0, 0.0, 0.2, 20.0, -0.1)
    gains = VFGains(0.1, 2 * math.sqrt(0.1))
    limits = Limits()
    return {"law_step_us": per_call_us(lambda: guide(state, ref, gains, 0.02, limits), 20000)}


def bench_closest() -> dict[str, float]:
    n = 100_000
    s = np.linspace(0.0, 20_000.0, n)
    x = 500.0 * np.sin(s / 800.0) + s * 0.1
    y = 300.0 * np.sin(s / 350.0)
    h = np.arctan2(np.gradient(y), np.gradient(x))
    path = RefPath(x, y, h, np.zeros(n), np.full(n, 20.0))
    cursor = path.cursor()
    # a vehicle moving along the path 0.4 m per query (20 m/s at 50 Hz), 1 m off
    idx = np.arange(0, n - 1, 2)
    px = (x[idx] + 1.0).tolist()
    py = (y[idx] - 1.0).tolist()
    cursor.closest(px[0], py[0])
    t0 = time.perf_counter()
    for a, b in zip(px, py, strict=True):
        cursor.closest(a, b)
    windowed = (time.perf_counter() - t0) / len(px) * 1e6
    k = 200
    t0 = time.perf_counter()
    for a, b in zip(px[:k], py[:k], strict=True):
        path.closest_brute(a, b)
    brute = (time.perf_counter() - t0) / k * 1e6
    return {
        "closest_point_windowed_us": windowed,
        "closest_point_brute_force_us": brute,
        "closest_point_path_vertices": n,
    }


def bench_sim() -> dict[str, Any]:
    scen = guidance.build(mission.load(ROOT / "configs" / "paper_path_following.yaml"))
    t0 = time.perf_counter()
    result = sim.run(scen)
    elapsed = time.perf_counter() - t0
    steps = len(result.log.rows)
    t1 = time.perf_counter()
    g = guidance.Guidance(scen)
    state = scen.start
    for n in range(steps):
        vs = VehicleState(state.x_m, state.y_m, state.heading_rad, state.speed_m_s)
        st = g.step(n * scen.dt_s, vs)
        state = scen.vehicle.step(state, st.command.speed_m_s, st.command.yaw_rate_rad_s, scen.dt_s)
    loop = time.perf_counter() - t1
    nlgl = sim.run(scen, "nlgl").metrics["max_cross_track_m"]
    vf = result.metrics["max_cross_track_m"]
    return {
        "sim_steps_per_s_with_metrics": steps / elapsed,
        "sim_steps_per_s_loop_only": steps / loop,
        "eq20_vf_max_cross_track_m": vf,
        "eq20_nlgl_l1_120_max_cross_track_m": nlgl,
        "eq20_nlgl_over_vf": nlgl / vf,
    }


def bench_tune() -> dict[str, Any]:
    """``vfmav tune``'s batch on the rover mission (the default grid, each set flown
    nominally and with the margin vehicle)."""
    try:
        from vfmav import tune
    except ImportError:  # a baseline from before tune
        return {}
    scen = guidance.build(mission.load(ROOT / "configs" / "rover_path_following.yaml"))
    result = tune.tune(scen)
    return {"tune_rover_gain_sets_per_s": result.rate}


def bench_sectors() -> dict[str, Any]:
    """One guidance step with eight ArduPilot-style sector readings and a 3 m circle in view
    (fused over 3 s, the repulsion and the brake): the avoidance's cost per pose, along a
    drive past it at 3 m/s while weaving (the readings precomputed from the world model)."""
    try:
        from vfmav.sectors import Sector
    except ImportError:  # a baseline from before the sector fusion
        return {}
    from vfmav.world import Circle, World

    sys.path.insert(0, str(ROOT))
    from sitl.sensors import cone_range

    doc = {
        "reference": {
            "mode": "path",
            "shape": "waypoints",
            "waypoints_m": [[0, 0], [200, 0]],
            "speed_m_s": 3,
        },
        "vehicle": {"preset": "ardupilot-rover"},
        "avoidance": {"enabled": True, "d_saf_m": 3, "scanner": {"range_m": 20}},
        "obstacles": [{"circle": {"centre_m": [40, 0], "radius_m": 3}}],
    }
    scen = guidance.build(mission.from_dict(doc))
    world = World((Circle(40.0, 0.0, 3.0),))
    half = math.radians(22.5)
    poses, readings = [], []
    for i in range(250):  # 10 s at 25 Hz from 20 m before the circle's edge
        t = i / 25.0
        x, psi = 17.0 + 1.5 * t, 0.3 * math.sin(t)
        poses.append((t, VehicleState(x, 0.0, psi, 3.0)))
        row = []
        for k in range(8):
            b = math.remainder(math.radians(45.0 * k), 2.0 * math.pi)
            r = cone_range(world, x, 0.0, psi, b, 2.0 * half, 200.0)
            row.append(Sector(b, half, math.inf if r is None else r, 200.0))
        readings.append(row)
    samples = []
    for _ in range(3):
        g = guidance.Guidance(scen)
        for (t, st), row in zip(poses, readings, strict=True):
            t0 = time.perf_counter()
            g.step(t, st, (), 0.04, row)
            samples.append((time.perf_counter() - t0) * 1e6)
    return {
        "avoid_step_8_sectors_median_us": float(np.median(samples)),
        "avoid_step_8_sectors_p99_us": float(np.percentile(samples, 99)),
    }


BASELINE = "1ceb6c8"
"""The last commit before the small-computer work (sans-I/O core, streams from the mission,
in-process lockstep): what "before" means in the table."""
GOALS: dict[str, tuple[str, float]] = {
    "service_cpu_percent_of_one_core_at_50hz": ("<=", 1.5),
    "service_lockstep_90s_50hz_speedup_x": (">=", 200.0),
    "demo_eq20_lockstep_total_wall_s": ("<=", 1.5),
    "latency_pose_to_setpoint_p99_us": ("<=", 1000.0),
    "law_step_us": ("<=", 10.0),
    "closest_point_windowed_us": ("<=", 10.0),
    "eq20_vf_max_cross_track_m": ("<=", 0.1),
    "demo_eq20_vf_max_cross_track_m": ("<=", 0.3),
    "eq20_nlgl_over_vf": (">=", 100.0),
    "tune_rover_gain_sets_per_s": (">=", 100.0),
    "demo_eq20_nlgl_over_vf": (">=", 100.0),
}


def figures() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for part in (bench_law, bench_closest, bench_sim, bench_tune, bench_sectors):
        out.update(part())
    extra = ROOT / "benchmarks" / "bench_mavlink.py"
    if extra.exists():
        sys.path.insert(0, str(extra.parent))
        import bench_mavlink

        out.update(bench_mavlink.run())
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


def baseline(rev: str) -> dict[str, Any] | str:
    """The baseline commit's own figures (its bench, its code), or why there are none."""
    try:
        with tempfile.TemporaryDirectory(prefix="vfmav-baseline-") as tmp:
            archive = subprocess.run(
                ["git", "-C", str(ROOT), "archive", rev], capture_output=True, check=True
            )
            subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
            print(f"bench: measuring the baseline {rev} (its own bench, in {tmp})", file=sys.stderr)
            env = {**os.environ, "PYTHONPATH": tmp}
            # its bytecode written first, as `make bench` writes this tree's: the same start-up
            subprocess.run(
                [sys.executable, "-m", "compileall", "-q", "-j0", "vfmav", "sitl"],
                cwd=tmp,
                capture_output=True,
                check=False,
            )
            # a bench of this kind prints its table unless asked for JSON; an older one, JSON
            bench = Path(tmp) / "benchmarks" / "bench.py"
            flags = ["--json", "--no-baseline"] if '"--json"' in bench.read_text() else []
            done = subprocess.run(
                [sys.executable, "benchmarks/bench.py", *flags],
                cwd=tmp,
                env=env,
                capture_output=True,
                text=True,
                timeout=1800,
            )
            if done.returncode != 0:
                return f"its bench failed: {done.stderr.strip().splitlines()[-1:]}"
            figures: dict[str, Any] = json.loads(done.stdout)
            return figures
    except json.JSONDecodeError:
        return "its bench printed no JSON"
    except (subprocess.CalledProcessError, FileNotFoundError) as exc:
        return f"no baseline ({exc})"


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def table(now: dict[str, Any], before: dict[str, Any], rev: str) -> str:
    rows = [("figure", f"before ({rev})", "now", "goal", "")]
    for key in now:
        goal = GOALS.get(key)
        verdict = ""
        if goal is not None and isinstance(now[key], int | float):
            op, target = goal
            ok = now[key] <= target if op == "<=" else now[key] >= target
            verdict = "met" if ok else "MISSED"
        rows.append(
            (
                key,
                _cell(before.get(key)),
                _cell(now[key]),
                f"{goal[0]} {goal[1]:g}" if goal else "",
                verdict,
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="this tree's figures as JSON only")
    p.add_argument(
        "--baseline", default=BASELINE, help="commit to compare with (default %(default)s)"
    )
    p.add_argument("--no-baseline", action="store_true", help="measure this tree only")
    args = p.parse_args()
    if args.json:
        print(json.dumps(figures(), indent=2))
        return
    before: dict[str, Any] | str = {}
    if not args.no_baseline:
        before = baseline(args.baseline)  # first: both measured on a machine in the same state
    print("bench: measuring this tree", file=sys.stderr)
    now = figures()
    if isinstance(before, str):
        print(f"bench: baseline {args.baseline}: {before}", file=sys.stderr)
        before = {}
    print(table(now, before, args.baseline))
    out = ROOT / "out"
    out.mkdir(exist_ok=True)
    (out / "bench.json").write_text(
        json.dumps({"now": now, "before": before, "baseline": args.baseline}, indent=2) + "\n",
        encoding="utf-8",
    )
    print(f"bench: figures also in {out / 'bench.json'}", file=sys.stderr)


if __name__ == "__main__":
    main()
