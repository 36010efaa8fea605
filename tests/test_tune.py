"""`vfmav tune`: the batch simulation against `vfmav sim`, the choice, the files and the CLI."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import config, vfmav

from vfmav import guidance, mission, sim, tune
from vfmav.reference import circle_path, waypoint_path

AGREE_M = 1e-3  # the batch and vfmav sim agree to 1 mm


def scenario(name: str, *overrides: str) -> guidance.Scenario:
    return guidance.build(mission.load(config(name), list(overrides)))


def assert_agrees(sc: guidance.Scenario, sets: tune.GainSets, pred: tune.Prediction) -> float:
    """Fly every set with vfmav.sim.run; return the worst position difference (m)."""
    assert pred.x is not None and pred.y is not None
    worst = 0.0
    for i in range(len(sets)):
        run = sim.run(tune.with_gains(sc, sets.take(i)))
        got = tune.run_figures(run, pred.settle_s)
        assert len(got["x"]) == pred.x.shape[0]
        diff = max(
            float(np.max(np.abs(got["x"] - pred.x[:, i]))),
            float(np.max(np.abs(got["y"] - pred.y[:, i]))),
        )
        worst = max(worst, diff)
        for key in ("peak_m", "rms_m", "late_peak_m", "final_error_m"):
            assert abs(got[key] - float(getattr(pred, key)[i])) < AGREE_M, (i, key)
        assert got["on_track"] == bool(pred.on_track[i])
        if got["acquired_s"] is None:
            assert not pred.acquired[i]
        else:
            assert got["acquired_s"] == pytest.approx(float(pred.acquired_s[i]))
            assert got["acquired_rms_m"] == pytest.approx(float(pred.acquired_rms_m[i]), abs=1e-6)
    assert worst < AGREE_M
    return worst


LEADS = tune.GainSets.of(
    [
        (1.5, 2.0 * math.sqrt(1.5), 0.65, 0.15),  # the mission's
        (0.5, 1.0, 0.3, 0.0),  # no yaw lead beside led sets
        (3.0, 2.0, 1.0, 0.3),
        (0.8, 2.5, 0.0, 0.45),
    ]
)


def test_batch_agrees_with_sim_on_rover_path_following() -> None:
    sc = scenario("rover_path_following")
    [pred] = tune.simulate(sc, LEADS, keep=True)
    assert pred.settle_s == 0.0  # starts on its path: the whole run is judged
    assert_agrees(sc, LEADS, pred)
    # and those figures are vfmav sim's own metrics
    run = sim.run(sc)
    assert float(pred.peak_m[0]) == pytest.approx(run.metrics["max_cross_track_m"], abs=1e-9)
    assert float(pred.rms_m[0]) == pytest.approx(run.metrics["rms_cross_track_m"], abs=1e-9)


def test_batch_agrees_with_sim_on_a_trajectory_off_its_start() -> None:
    sc = scenario("rover_curve")  # trajectory, starts at rest 25 m off
    sets = tune.GainSets.of([(0.4, 1.26, 0.65, 0.15), (0.1, 0.632, 0.3, 0.0), (1.0, 1.0, 1.0, 0.3)])
    [pred] = tune.simulate(sc, sets, keep=True)
    assert pred.settle_s == pytest.approx(sc.duration_s / 3.0, abs=sc.dt_s)
    assert_agrees(sc, sets, pred)


def test_batch_agrees_with_sim_on_the_papers_ideal_vehicle() -> None:
    sc = scenario("paper_path_following", "sim.duration_s=40")
    sets = tune.GainSets.of([(0.1, 2 * math.sqrt(0.1), 0.0, 0.0), (0.3, 0.5, 0.0, 0.0)])
    [pred] = tune.simulate(sc, sets, keep=True)
    assert_agrees(sc, sets, pred)


def test_batch_agrees_with_sim_with_the_velocity_bias_identify_measures() -> None:
    sc = scenario("rover_path_following", "vehicle.estimate.velocity_bias_rad=0.005")
    assert sc.estimate.velocity_bias_rad == 0.005
    [pred] = tune.simulate(sc, LEADS, keep=True)
    assert_agrees(sc, LEADS, pred)
    # and the bias is in both: without it the batch flies another run
    [unbiased] = tune.simulate(scenario("rover_path_following"), LEADS, keep=True)
    assert pred.x is not None and unbiased.x is not None
    assert np.max(np.abs(pred.y - unbiased.y)) > 1e-2


def test_batch_agrees_with_sim_with_the_wander_identify_measures_on_px4() -> None:
    # (on the car's mission: on rover_path_following_px4 with the first set's gains the speed
    # channel rings at the acceleration limit, a branch each step, and the two runs part by
    # 8 mm at 52 s)
    wander = (
        "vehicle.estimate.heading_wander_rad=0.067",
        "vehicle.estimate.heading_wander_s=3.1",
        "vehicle.estimate.velocity_wander_rad=0.1",
        "vehicle.estimate.velocity_wander_s=12.8",
        "vehicle.estimate.velocity_wander_m_s=0.1",  # and the velocity's own, in m/s
    )
    # PX4's course filter: the heading's wander reaches the law as well as the velocity's
    filtered = "guidance.course_filter_s=20"
    sc = scenario("rover_path_following", filtered, *wander)
    assert sc.estimate.wanders
    [pred] = tune.simulate(sc, LEADS, keep=True)
    assert_agrees(sc, LEADS, pred)
    [still] = tune.simulate(scenario("rover_path_following", filtered), LEADS)
    assert float(np.min(pred.peak_m - still.peak_m)) > 0.02  # the wander is flown


def test_batch_agrees_with_sim_with_the_acceleration_coupling_identify_measures() -> None:
    # rover_curve starts at rest and speeds up: the coupling acts
    coupled = ("vehicle.estimate.heading_bias_rad=0.021", "vehicle.estimate.velocity_coupling_s=1")
    sets = tune.GainSets.of([(0.4, 1.26, 0.65, 0.15), (1.0, 1.0, 1.0, 0.3)])
    sc = scenario("rover_curve", *coupled)
    [pred] = tune.simulate(sc, sets, keep=True)
    assert_agrees(sc, sets, pred)
    [plain] = tune.simulate(scenario("rover_curve", coupled[0]), sets, keep=True)
    assert pred.x is not None and plain.x is not None
    assert np.max(np.abs(pred.x - plain.x)) > 1e-2  # and it is flown


def test_batch_agrees_with_sim_on_a_skid_steered_waypoint_mission() -> None:
    sc = scenario("rover_waypoints", "vehicle.preset=ardupilot-rover-skid")
    assert sc.vehicle.limits.steering == "skid" and sc.vehicle.limits.speed_bound
    sets = tune.GainSets.of([(0.4, 1.26, 0.4, 0.15), (1.2, 1.5, 0.6, 0.25)])
    [pred] = tune.simulate(sc, sets, keep=True)
    assert_agrees(sc, sets, pred)


def test_margin_group_is_the_margin_vehicle_flown_alone() -> None:
    """Nominal and margin vehicles share one batch (own dead-time queues and lags): each
    group is what vfmav sim gives on its vehicle."""
    sc = scenario("rover_path_following", "sim.duration_s=30")
    car = tune.margin_vehicle(sc.vehicle, 1.5, sc.dt_s)
    assert car.inner.yaw_dead_time_s == pytest.approx(1.5 * sc.vehicle.inner.yaw_dead_time_s)
    assert car.lags.speed_tau_s == pytest.approx(1.5 * sc.vehicle.lags.speed_tau_s)
    sets = tune.GainSets.of([(1.5, 2.0 * math.sqrt(1.5), 0.65, 0.15), (4.0, 2.0, 0.9, 0.3)])
    nominal, margin = tune.simulate(sc, sets, [sc.vehicle, car], keep=True)
    assert_agrees(sc, sets, nominal)
    assert_agrees(dataclasses.replace(sc, vehicle=car), sets, margin)
    assert nominal.x is not None and margin.x is not None
    assert np.max(np.abs(nominal.x - margin.x)) > 1e-3  # the margin run is another run


def test_ideal_vehicle_margin_adds_a_sampling_lag() -> None:
    sc = scenario("paper_curve")
    car = tune.margin_vehicle(sc.vehicle, 1.5, sc.dt_s)
    assert car.lags.yaw_rate_tau_s == pytest.approx(0.5 * sc.dt_s)
    assert car.inner.ideal  # same sub-steps: one batch


def test_cross_track_is_the_metrics_distance() -> None:
    rng = np.random.default_rng(1)
    paths = [
        waypoint_path([(0, 0), (60, 0), (60, 40), (0, 40), (0, 80)], 10.0, 5.0, 0.25),
        waypoint_path([(0, 0), (50, 0), (0, 3)], 0.0, 5.0, 0.5),  # sharp corner, close legs
        circle_path((0.0, 0.0), 20.0, 5.0, spacing_m=0.5),
    ]
    for path in paths:
        segs = tune._Segments(path)
        n = 400
        cross = tune._CrossTrack(segs, n)
        # points near the path drift along it, a few jump far off and back
        j = rng.integers(0, path.n_segments, n)
        for _ in range(30):
            j = np.clip(j + rng.integers(-2, 4, n), 0, path.n_segments - 1)
            off = rng.normal(0.0, 0.5, n) * np.where(rng.random(n) < 0.1, 30.0, 1.0)
            px = path.x[j] + off * -np.sin(path.heading[j])
            py = path.y[j] + off * np.cos(path.heading[j])
            got = cross.distances(px, py, None)
            assert np.max(np.abs(got - path.distances(px, py))) < 1e-9


def test_batch_cursor_is_the_path_cursor() -> None:
    """Same matches as PathCursor, slides included (points that jump several windows)."""
    rng = np.random.default_rng(2)
    for path in (
        waypoint_path([(0, 0), (30, 0), (30, 30), (0, 30), (0, 2)], 5.0, 5.0, 0.25),
        circle_path((0.0, 0.0), 5.0, 2.0, spacing_m=0.5),
    ):
        n = 50
        segs = tune._Segments(path)
        batch = tune._Cursor(segs, n)
        cursors = [path.cursor() for _ in range(n)]
        s = rng.uniform(0.0, path.length_m, n)
        for _ in range(40):
            s = np.mod(s + rng.uniform(-1.0, 6.0, n), path.length_m)
            px = np.interp(s, path.s, path.x) + rng.normal(0, 1.0, n)
            py = np.interp(s, path.s, path.y) + rng.normal(0, 1.0, n)
            j, u = batch.closest(px, py)
            for i in range(n):
                m = cursors[i].closest(float(px[i]), float(py[i]))
                assert m.index == int(j[i])
                assert m.s_m == pytest.approx(path.match(int(j[i]), float(u[i]), 0, 0).s_m)


def pred(peak: list[float], rms: list[float], on: list[bool] | None = None) -> tune.Prediction:
    n = len(peak)
    a = np.asarray
    return tune.Prediction(
        peak_m=a(peak, float),
        rms_m=a(rms, float),
        late_peak_m=a(peak, float),
        acquired_s=np.zeros(n),
        acquired_rms_m=a(rms, float),
        final_error_m=np.zeros(n),
        on_track=a(on if on is not None else [True] * n),
        settle_s=0.0,
        tolerance_m=1.0,
    )


def test_choice_is_least_peak_then_rms_among_admissible() -> None:
    nominal = pred([0.10, 0.102, 0.05, 0.2], [0.05, 0.03, 0.01, 0.001])
    margin = pred([0.2, 0.2, 1.5, 0.3], [0.1, 0.1, 0.5, 0.1])  # set 2 breaks the margin
    ok = tune.admissible(nominal, margin)
    assert ok.tolist() == [True, True, False, True]
    assert tune.choose(nominal, ok) == 1  # peaks 0.100 / 0.102 tie (5 mm): the lower RMS
    assert tune.choose(nominal, np.zeros(4, dtype=bool)) is None
    # a growing oscillation: the margin's last quarter far above the nominal's
    grown = dataclasses.replace(margin, late_peak_m=np.array([0.9, 0.1, 0.1, 0.1]))
    assert not tune.admissible(nominal, grown)[0]


# -- the command line ----------------------------------------------------------------------


def short_mission(
    tmp_path: Path, name: str = "rover_path_following", seconds: float = 30.0
) -> Path:
    data = yaml.safe_load(config(name).read_text())
    data["sim"]["duration_s"] = seconds
    data["reference"]["segments"] = data["reference"]["segments"][:2]
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


SMALL = ["--k", "0.8,1.5,3", "--zeta", "0.8,1.2", "--speed-lead", "0.65", "--yaw-lead", "0.1,0.2"]


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], Path]:
    tmp = tmp_path_factory.mktemp("tune")
    m = short_mission(tmp)
    out = tmp / "tuned.yaml"
    png = tmp / "map.png"
    r = vfmav("tune", str(m), *SMALL, "--json", "--write", str(out), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    return m, json.loads(r.stdout), tmp


def test_json_holds_the_choice_margin_and_rate(tuned: tuple[Path, dict[str, Any], Path]) -> None:
    m, out, tmp = tuned
    assert out["sets"] == 1 + 3 * 2 * 1 * 2
    assert out["rate_sets_per_s"] > 0 and out["seconds"] > 0
    assert out["margin"]["factor"] == 1.5
    assert out["margin"]["yaw_dead_time_s"] == pytest.approx(0.15)
    assert out["margin"]["peak_bound_m"] == 1.0
    assert "x1.5" in out["margin"]["rule"]
    assert out["judged_from_s"] == 0.0
    chosen, mine = out["chosen"], out["mission_gains"]
    assert chosen["admissible"]
    assert chosen["k"] in (0.8, 1.5, 3.0) and chosen["yaw_lead_s"] in (0.1, 0.2)
    assert chosen["c"] == pytest.approx(chosen["zeta"] * 2 * math.sqrt(chosen["k"]))
    assert chosen["peak_m"] <= mine["peak_m"] + 1e-12 or not mine["admissible"]
    assert out["improvement"]["peak"] == pytest.approx(chosen["peak_m"] / mine["peak_m"] - 1)
    # the mission's own figures are vfmav sim's metrics (it starts on its path)
    run = sim.run(guidance.build(mission.load(m)))
    assert mine["peak_m"] == pytest.approx(run.metrics["max_cross_track_m"], abs=AGREE_M)
    assert mine["rms_m"] == pytest.approx(run.metrics["rms_cross_track_m"], abs=AGREE_M)
    assert out["check"]["difference_m"] < AGREE_M
    assert out["plot"] == str(tmp / "map.png") and (tmp / "map.png").stat().st_size > 1000


def test_written_mission_loads_and_reproduces(tuned: tuple[Path, dict[str, Any], Path]) -> None:
    m, out, tmp = tuned
    written = tmp / "tuned.yaml"
    assert out["written"] == str(written)
    tm = mission.load(written)
    chosen = out["chosen"]
    assert (tm.guidance.k, tm.guidance.c) == (chosen["k"], chosen["c"])
    assert tm.guidance.speed_lead_s == chosen["speed_lead_s"]
    assert tm.guidance.yaw_lead_s == chosen["yaw_lead_s"]
    original = mission.load(m)
    assert tm.vehicle == original.vehicle
    assert [(g.duration_s, g.speed_m_s, g.yaw_rate_rad_s.text) for g in tm.reference.segments] == [
        (g.duration_s, g.speed_m_s, g.yaw_rate_rad_s.text) for g in original.reference.segments
    ]
    run = sim.run(guidance.build(tm))
    assert run.metrics["max_cross_track_m"] == pytest.approx(chosen["peak_m"], abs=AGREE_M)
    assert run.metrics["rms_cross_track_m"] == pytest.approx(chosen["rms_m"], abs=AGREE_M)


def test_text_output_states_rate_margin_and_plot(tmp_path: Path) -> None:
    m = short_mission(tmp_path, seconds=20.0)
    r = vfmav("tune", str(m), *SMALL, "--plot", str(tmp_path / "p.png"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    text = r.stdout
    assert "gain sets/s" in text and "margin:" in text and "x1.5" in text
    assert "chosen" in text and "mission" in text
    assert f"plot:       {tmp_path / 'p.png'}" in text
    assert r.stderr == ""  # no progress bar when stderr is not a terminal


def test_vehicle_file_replaces_the_vehicle(tmp_path: Path) -> None:
    m = short_mission(tmp_path)
    v = tmp_path / "vehicle.yaml"
    v.write_text(
        "vehicle:\n  preset: ardupilot-rover-skid\n  lags: {speed_tau_s: 0.5}\n"
        "  inner_loop: {yaw_dead_time_s: 0.08}\n"
    )
    data, sc = tune.load(str(m), str(v))
    assert sc.vehicle.limits.steering == "skid"
    assert sc.vehicle.lags.speed_tau_s == 0.5 and sc.vehicle.inner.yaw_dead_time_s == 0.08
    assert sc.start == scenario("rover_path_following").start  # the mission's start is kept
    assert data["vehicle"]["preset"] == "ardupilot-rover-skid"
    r = vfmav("tune", str(m), "--vehicle", str(v), *SMALL, "--json", "--no-plot")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["vehicle"] == str(v)
    assert out["margin"]["yaw_dead_time_s"] == pytest.approx(0.12)


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("missing", "cannot read"),
        ("bad_yaml", "bad YAML"),
        ("nlgl", "guidance.law"),
        ("avoidance", "avoidance.enabled"),
        ("bad_field", "guidance.k"),
        ("bad_k", "--k"),
        ("bad_vehicle_field", "vehicle.lags.speed_tau_s"),
        ("no_vehicle_block", "vehicle"),
        ("write_folder", "--write"),
    ],
)
def test_bad_input_is_one_line(tmp_path: Path, case: str, expect: str) -> None:
    m = short_mission(tmp_path, seconds=10.0)
    args = [str(m), *SMALL, "--no-plot"]
    named = str(m)
    if case == "missing":
        args[0] = named = str(tmp_path / "nope.yaml")
    elif case == "bad_yaml":
        args[0] = named = str(write(tmp_path, "bad.yaml", "reference: [unclosed\n"))
    elif case == "nlgl":
        args[0] = named = str(
            write(tmp_path, "n.yaml", m.read_text().replace("law: vf", "law: nlgl"))
        )
    elif case == "avoidance":
        args[0] = named = str(config("paper_obstacle"))
    elif case == "bad_field":
        args[0] = named = str(write(tmp_path, "k.yaml", m.read_text().replace("k: 1.5", "k: -1")))
    elif case == "bad_k":
        args[1:3] = ["--k", "1,abc"]
        named = "--k"
    elif case in ("bad_vehicle_field", "no_vehicle_block"):
        text = "vehicle: {lags: {speed_tau_s: -2}}\n" if case == "bad_vehicle_field" else "x: 1\n"
        named = str(write(tmp_path, "v.yaml", text))
        args += ["--vehicle", named]
    elif case == "write_folder":
        named = str(tmp_path / "no" / "such" / "out.yaml")
        args += ["--write", named]
    r = vfmav("tune", *args)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("vfmav: error: ") and named in lines[0] and expect in lines[0]
    assert "Traceback" not in r.stderr
