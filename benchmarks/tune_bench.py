"""How fast `vfmav tune` flies gain sets, and how close it is to `vfmav sim`.

    python benchmarks/tune_bench.py [MISSION ...]   (default: rover_path_following)

For each mission: the default grid, each set flown nominally and with the margin vehicle in
one batch (what `vfmav tune` does), timed; then the mission's gains and the chosen ones
flown again with the batch keeping their trajectories and with `vfmav.sim.run`, and the
largest difference of the true positions over the run printed.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vfmav import guidance, mission, sim, tune  # noqa: E402


def bench(name: str) -> None:
    sc = guidance.build(mission.load(ROOT / "configs" / f"{name}.yaml"))
    t0 = time.perf_counter()
    result = tune.tune(sc)
    wall = time.perf_counter() - t0
    g = result.grid
    print(
        f"{name}: {len(result.sets)} gain sets (k {len(g.k)} x zeta {len(g.zeta)} x speed lead "
        f"{len(g.speed_lead_s)} x yaw lead {len(g.yaw_lead_s)} + the mission's), "
        f"{result.steps} steps of {sc.dt_s:g} s, nominal and margin runs"
    )
    print(
        f"  simulated in {result.seconds:.2f} s: {result.rate:.0f} gain sets/s "
        f"({wall:.2f} s with the choice)"
    )
    picks = [0] + ([result.best] if result.best not in (None, 0) else [])
    sets = tune.GainSets.of([result.sets.take(i) for i in picks])
    [pred] = tune.simulate(sc, sets, keep=True)
    assert pred.x is not None and pred.y is not None
    for col, i in enumerate(picks):
        run = sim.run(tune.with_gains(sc, result.sets.take(i)))
        got = tune.run_figures(run, pred.settle_s)
        diff = max(
            float(np.max(np.abs(got["x"] - pred.x[:, col]))),
            float(np.max(np.abs(got["y"] - pred.y[:, col]))),
        )
        label = "mission" if i == 0 else "chosen"
        print(
            f"  {label:8s} peak {pred.peak_m[col]:.4g} m, RMS {pred.rms_m[col]:.4g} m; "
            f"vfmav sim {got['peak_m']:.4g} m, {got['rms_m']:.4g} m; "
            f"positions agree to {diff:.1g} m"
        )


def main() -> None:
    for name in sys.argv[1:] or ["rover_path_following"]:
        bench(name)


if __name__ == "__main__":
    main()
