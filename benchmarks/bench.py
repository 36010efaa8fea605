"""`make bench`: figures for the core (and, when present, the SITL and service), as JSON.

Each figure is the median of repeated timings on this machine; nothing here asserts.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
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


def main() -> None:
    figures: dict[str, Any] = {}
    for part in (bench_law, bench_closest, bench_sim):
        figures.update(part())
    extra = ROOT / "benchmarks" / "bench_mavlink.py"
    if extra.exists():
        sys.path.insert(0, str(extra.parent))
        import bench_mavlink

        figures.update(bench_mavlink.run())
    print(
        json.dumps(
            {k: (round(v, 4) if isinstance(v, float) else v) for k, v in figures.items()}, indent=2
        )
    )


if __name__ == "__main__":
    main()
