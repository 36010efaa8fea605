"""Guidance through the ardupilot-rover inner loops, end to end (the real SITL, sockets,
pymavlink): the rover missions, the speed channel against a raised cap, and ``vfmav identify``
recovering the preset it is run against."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sitl_harness import (
    GUIDED,
    ROOT,
    arm,
    cli,
    cli_process,
    connect,
    demo,
    set_mode,
    sitl,
    world_file,
)

from vfmav import guidance, mission
from vfmav import identify as identify_mod

pytestmark = pytest.mark.e2e


def test_rover_path_following_meets_0_3_m_peak_and_0_1_m_rms_with_a_2_degree_bias() -> None:
    m = mission.load(ROOT / "configs" / "rover_path_following.yaml")
    assert m.vehicle.preset == "ardupilot-rover"
    assert m.vehicle.estimate.heading_bias_rad == pytest.approx(np.radians(2.0))
    vf = demo("rover_path_following")
    assert vf["max_cross_track_m"] <= 0.3 and vf["rms_cross_track_m"] <= 0.1
    others = {
        "paper form": demo("rover_path_following", "--set", "guidance.form=paper"),
        "nlgl 15": demo("rover_path_following", "--law", "nlgl"),
        "nlgl 30": demo("rover_path_following", "--law", "nlgl", "--set", "guidance.nlgl.l1_m=30"),
    }
    for name, o in others.items():
        assert o["max_cross_track_m"] > vf["max_cross_track_m"], name
        assert o["rms_cross_track_m"] > vf["rms_cross_track_m"], name


def speeds(out: Path, name: str) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    with (out / f"{name}_vf.csv").open() as f:
        rows = list(csv.DictReader(f))
    return (
        np.array([float(r["t_s"]) for r in rows]),
        np.array([float(r["speed_m_s"]) for r in rows]),
    )


@pytest.mark.parametrize("cap", [6.0, 8.0])
def test_speed_holds_v_r_within_0_3_m_s_whatever_the_cap(tmp_path: Path, cap: float) -> None:
    demo(
        "rover_path_following",
        "--out",
        str(tmp_path),
        "--set",
        f"vehicle.limits.speed_max_m_s={cap}",
    )
    t, v = speeds(tmp_path, "rover_path_following")
    steady = (t >= 10.0) & (t <= 85.0)  # after the start, before the brake at the path's end
    assert steady.sum() > 1000
    assert np.max(np.abs(v[steady] - 5.0)) <= 0.3
    assert v.max() < 5.3  # a higher cap is not ridden


def test_rover_curve_catches_up_from_rest_and_settles() -> None:
    m = demo("rover_curve")
    assert m["final_tracking_error_m"] < 0.2
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 30.0


def test_rover_obstacle_is_passed_seen_only_through_the_sensors() -> None:
    m = demo("rover_obstacle")
    assert m["collisions"] == 0
    assert m["min_obstacle_clearance_m"] >= 3.0
    assert m["final_tracking_error_m"] < 0.2


# -- vfmav identify ------------------------------------------------------------------------
def identify(conn: str, *extra: str) -> subprocess.CompletedProcess[str]:
    return cli("identify", "--connect", conn, *extra)


def preset_values() -> dict[str, float]:
    v = mission.from_dict(
        {"reference": {"segments": [{"duration_s": 1}]}, "vehicle": {"preset": "ardupilot-rover"}}
    ).vehicle
    values = {
        "accel_max_m_s2": v.limits.accel_max_m_s2,
        "speed_tau_s": v.lags.speed_tau_s,
        "yaw_rate_tau_s": v.lags.yaw_rate_tau_s,
    }
    for block in (v.inner_loop, v.estimate):
        for name, value in block.__dict__.items():
            values[name] = value
    return values


def identified(tmp_path: Path, world_yaml: str) -> tuple[dict[str, Any], str]:
    world = world_file(tmp_path, world_yaml)
    with sitl("--world", str(world), "--lockstep") as s:
        pilot = connect(s.tcp(), source_system=250)
        assert set_mode(pilot, GUIDED) == 0 and arm(pilot) == 0
        r = identify(s.tcp(), "--json")
        pilot.close()
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout), r.stderr


def test_identify_recovers_every_preset_parameter_within_20_percent(tmp_path: Path) -> None:
    # GIVEN the preset with the velocity bias identify measured on the real car (0.28 deg)
    got, _ = identified(
        tmp_path,
        "vehicle: {preset: ardupilot-rover, estimate: {velocity_bias_rad: 0.005}}\n"
        "sitl: {seed: 5}\n",
    )
    want = {**preset_values(), "velocity_bias_rad": 0.005}
    assert set(want) <= set(got)
    for name, value in want.items():
        if name == "velocity_bias_rad":  # 0.02 m of position noise on chords of 10-30 m
            assert got[name] == pytest.approx(value, abs=0.0015), name
        elif name.endswith("_wander_rad"):  # none in the preset: what is left is under 0.3 deg
            assert value == 0.0 and got[name] < np.radians(0.3), name
        elif name.endswith("_wander_m_s"):  # nor here: under a third of the white 0.03 m/s
            assert value == 0.0 and got[name] < 0.01, name
        elif not name.endswith("_wander_s"):  # (the time of a wander of 0 is no figure)
            assert got[name] == pytest.approx(value, rel=0.2), name
    # THEN its steering too: a car (no turn at standstill), its least radius, its lateral
    # limit, the autopilot's speed cap
    assert got["steering"] == "ackermann"
    assert got["turn_radius_min_m"] == pytest.approx(0.907, rel=0.1)
    assert got["lateral_accel_max_m_s2"] == pytest.approx(5.51, rel=0.1)
    assert got["speed_max_m_s"] == pytest.approx(5.0, rel=0.05)
    assert got["telemetry_rate_hz"] == 50.0


def straight_runs(directions_deg: list[float], bias_deg: list[float]) -> tuple[Any, Any]:
    """Straight runs of 20 samples at 3 m/s, each along its own direction, whose reported
    velocity points ``bias_deg`` off its track."""
    a: dict[str, list[float]] = {"x": [], "y": [], "vx": [], "vy": []}
    runs, x, y = [], 0.0, 0.0
    for d, b in zip(directions_deg, bias_deg, strict=True):
        track, vel = np.radians(d), np.radians(d + b)
        start = len(a["x"])
        for _ in range(20):
            a["x"].append(x)
            a["y"].append(y)
            a["vx"].append(3.0 * np.cos(vel))
            a["vy"].append(3.0 * np.sin(vel))
            x, y = x + 0.1 * np.cos(track), y + 0.1 * np.sin(track)
        runs.append(np.arange(start, len(a["x"])))
    return {k: np.asarray(v) for k, v in a.items()}, runs


def test_noise_is_read_on_the_samples_own_times_not_by_index() -> None:
    # GIVEN a position at 3 m/s with 1 mm of white noise, streamed as ArduPilot streams 40 Hz
    # from its 50 Hz loop (20, 20, 20, 40 ms) and as PX4 streams 50 Hz (16, 24 ms)
    rng = np.random.default_rng(4)
    for pattern in ([0.02, 0.02, 0.02, 0.04], [0.016, 0.024]):
        t = np.concatenate(([0.0], np.cumsum(np.tile(pattern, 400))))
        x = 3.0 * t + 0.001 * rng.standard_normal(len(t))
        got = identify_mod._white_noise_std(identify_mod._line_residuals(t, x))
        # THEN 1 mm, where by index the speed times the jitter reads as centimetres
        assert got == pytest.approx(0.001, rel=0.15)
        by_index = identify_mod._white_noise_std((x[2:] - 2 * x[1:-1] + x[:-2]) / np.sqrt(6.0))
        assert by_index > 0.005
        assert identify_mod.sample_interval_s(t) == pytest.approx(np.mean(pattern))


def test_identify_takes_a_velocity_bias_the_runs_agree_on_and_not_a_wander(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # GIVEN straight runs in four directions whose velocity is 0.3-0.5 deg off the track
    a, runs = straight_runs([0, 90, 200, 300], [0.3, 0.5, 0.4, 0.4])
    assert np.degrees(identify_mod.velocity_bias(a, runs)) == pytest.approx(0.4, abs=0.01)
    # GIVEN runs that disagree by degrees (PX4's velocity direction wanders): no bias, said
    a, runs = straight_runs([0, 90, 200, 300], [5.0, -4.0, 3.0, -2.5])
    with caplog.at_level("INFO", logger="vfmav.identify"):
        assert identify_mod.velocity_bias(a, runs) == 0.0
    assert "a wander, not a bias" in caplog.text


def gauss_markov_runs(
    tau_s: float, lengths_s: list[float], dt: float = 0.04, seed: int = 1
) -> tuple[Any, Any, Any]:
    """A unit first-order Gauss-Markov error seen in separate runs (t, runs, error)."""
    rng = np.random.default_rng(seed)
    a = np.exp(-dt / tau_s)
    parts, runs, start = [], [], 0
    for length in lengths_s:
        n = round(length / dt)
        x = np.empty(n)
        x[0] = rng.standard_normal()
        for i in range(1, n):
            x[i] = a * x[i - 1] + np.sqrt(1.0 - a * a) * rng.standard_normal()
        parts.append(np.concatenate([x, np.full(10, np.nan)]))
        runs.append(np.arange(start, start + n))
        start += n + 10
    error = np.concatenate(parts)
    return np.arange(len(error)) * dt, runs, error


PLAN_RUNS_S = [123.0, 6.0, 5.0, 4.0, 4.0, 3.0, 2.0]
"""The steady runs identify's plan gives the wander fit (the circle, the straights and the yaw
steps), less each one's settling and chord ends."""


@pytest.mark.parametrize("tau_s", [12.0, 4.0])
def test_wander_fit_reads_the_correlation_time_from_runs_as_long_as_the_plan_s(
    tau_s: float,
) -> None:
    # GIVEN forty draws of a wander seen in runs as long as the plan's, each taken less its own
    # mean (which takes away much of what is slower than the run)
    got = np.array(
        [
            identify_mod.wander(*gauss_markov_runs(tau_s, PLAN_RUNS_S, seed=s), 3.0)
            for s in range(40)
        ]
    )
    # THEN the fit, which expects the means taken out, reads both within 25% at the median
    # (a single run does not: the 10-90% range of the 12 s wander's reads is about 5-30 s)
    assert float(np.median(got[:, 1])) == pytest.approx(tau_s, rel=0.25)
    assert float(np.median(got[:, 0])) == pytest.approx(1.0, rel=0.1)


def test_mean_removed_covariance_is_exact_for_a_wander_seen_across_a_turning_track() -> None:
    # GIVEN a unit north-east Gauss-Markov error seen across a track turning w a sample
    n, a, w = 40, 0.9, 0.05
    i = np.arange(n)
    lag = np.abs(i[:, None] - i[None, :])
    cov = a**lag * np.cos(w * (i[:, None] - i[None, :]))  # cross-track: |a|^k cos(w k)
    centre = np.eye(n) - np.full((n, n), 1.0 / n)
    removed = centre @ cov @ centre  # less the window's mean
    for k in (0, 1, 5, 17):
        exact = float(np.mean(np.diagonal(removed, offset=k)))
        # THEN the complex one-step correlation gives it, and the real one does not
        assert identify_mod.mean_removed_covariance(n, k, a * np.exp(1j * w)) == pytest.approx(
            exact, abs=1e-12
        )
    assert abs(identify_mod.mean_removed_covariance(n, 17, a) - exact) > 0.01


def test_wander_fit_reads_a_north_east_error_across_a_turning_track_at_its_own_time() -> None:
    # GIVEN a 3 s wander of the velocity in north and east, seen across tracks that turn at
    # 0.5 rad/s in a hundred runs of 20 s, each less its own mean
    dt, tau, per_run = 0.02, 3.0, 1000
    a = math.exp(-dt / tau)
    rng = np.random.default_rng(6)
    across, track, runs = [], [], []
    for r in range(100):
        e = np.empty((per_run, 2))
        e[0] = rng.standard_normal(2)
        for j in range(1, per_run):
            e[j] = a * e[j - 1] + math.sqrt(1.0 - a * a) * rng.standard_normal(2)
        course = rng.uniform(-math.pi, math.pi) + 0.5 * dt * np.arange(per_run)
        across.append(-e[:, 0] * np.sin(course) + e[:, 1] * np.cos(course))
        track.append(course)
        runs.append(np.arange(r * per_run, (r + 1) * per_run))
    t = np.arange(100 * per_run) * dt
    error, course_all = np.concatenate(across), np.angle(np.exp(1j * np.concatenate(track)))
    sd, seen_tau = identify_mod.wander(t, runs, error, 3.0, course_all)
    # THEN the fit that knows the track turns reads it within 20%, where one that does not
    # reads it short (the error turning away looks like it forgetting). Over seeds 0-19 the
    # first read 2.5-3.6 s, the second 1.4-1.8 s; this seed is the first's lowest
    assert seen_tau == pytest.approx(tau, rel=0.2) and sd == pytest.approx(1.0, rel=0.15)
    assert identify_mod.wander(t, runs, error, 3.0)[1] < 0.7 * tau


def test_wander_fit_takes_out_each_run_s_mean_as_it_expects_and_not_white_noise() -> None:
    # GIVEN a 10 s wander seen in forty runs of 20 s, each less its own mean
    t, runs, error = gauss_markov_runs(10.0, [20.0] * 40)
    sd, tau = identify_mod.wander(t, runs, error, default_s=3.0)
    # THEN it is read within 25%
    assert tau == pytest.approx(10.0, rel=0.25) and sd == pytest.approx(1.0, rel=0.15)
    # where the plain correlation at 1 s of those runs reads some 3 s: an estimator that
    # forgot the means it took out would fail above
    k = 25
    segs = [error[r] - error[r].mean() for r in runs]
    rho = sum(float(np.sum(x[:-k] * x[k:])) for x in segs) / sum(float(np.sum(x * x)) for x in segs)
    assert -1.0 / np.log(rho) < 5.0
    # and white noise, which the fit's lags leave out, does not move it, nor alone make one
    noisy = error + 0.5 * np.random.default_rng(2).standard_normal(len(error))
    assert identify_mod.wander(t, runs, noisy, 3.0)[1] == pytest.approx(tau, rel=0.2)
    white = 0.5 * np.random.default_rng(3).standard_normal(len(t))
    assert identify_mod.wander(t, runs, white, 3.0)[0] < 0.05


def test_identify_measures_the_slow_wander_of_heading_and_velocity_px4_has(
    tmp_path: Path,
) -> None:
    # GIVEN PX4's SIH rover's estimate with a wander of the size and times its real runs
    # show: the heading some 4 degrees off the track over many seconds, the velocity 0.25 m/s
    # off on each axis over a few (identify on the real rover: 0.27-0.28 m/s over 1.8-2.2 s)
    wander = {
        "heading_wander_rad": 0.07,
        "heading_wander_s": 12.0,
        "velocity_wander_m_s": 0.25,
        "velocity_wander_s": 3.0,
    }
    est = ", ".join(f"{k}: {v}" for k, v in wander.items())
    got, stderr = identified(
        tmp_path,
        f"vehicle: {{preset: px4-rover-ackermann, estimate: {{{est}}}}}\nsitl: {{seed: 4}}\n",
    )
    # THEN each within what one run of the plan can tell, and the velocity's as m/s, not as an
    # angle. Seeds 1-10 read the velocity's 0.21-0.29 m/s over 2.2-7.1 s (median 3.0 s); read
    # as if the track did not turn, 2.0-2.8 s in seven, 4.0-4.5 s in two, 22 s in one (median
    # 2.5 s)
    assert got["heading_wander_rad"] == pytest.approx(wander["heading_wander_rad"], rel=0.4)
    assert 3.0 <= got["heading_wander_s"] <= 60.0
    assert got["velocity_wander_m_s"] == pytest.approx(wander["velocity_wander_m_s"], rel=0.2)
    assert 2.0 <= got["velocity_wander_s"] <= 8.0
    assert got["velocity_wander_rad"] == 0.0
    assert got["velocity_bias_rad"] == 0.0 and "a wander, not a bias" in stderr


def test_identify_measures_the_velocity_error_from_acceleration_through_the_heading_bias(
    tmp_path: Path,
) -> None:
    # GIVEN the car with an estimate as smooth as ArduPilot SITL's (identify there: 1-2 mm,
    # 0.1 mm/s) whose velocity errs by its heading bias times the acceleration, taken out
    # in 1 s (identify on the real car: 0.93 s)
    est = "heading_bias_rad: 0.021, velocity_coupling_s: 1.0, position_noise_m: 0.002"
    got, _ = identified(
        tmp_path,
        f"vehicle: {{preset: ardupilot-rover, estimate: {{{est}, velocity_noise_m_s: 0.001}}}}\n"
        "sitl: {seed: 1}\n",
    )
    assert got["velocity_coupling_s"] == pytest.approx(1.0, rel=0.15)
    assert got["heading_bias_rad"] == pytest.approx(0.021, rel=0.1)


def test_identify_tells_a_skid_steer_from_a_car_and_measures_its_pivot(tmp_path: Path) -> None:
    # GIVEN the skid-steered preset behind ArduPilot's scheduler rule (50 Hz streams denied)
    got, stderr = identified(
        tmp_path, "vehicle: {preset: ardupilot-rover-skid}\nsitl: {seed: 2, loop_rate_hz: 50}\n"
    )
    assert got["steering"] == "skid" and got["turn_radius_min_m"] == 0.0
    assert got["pivot_yaw_rate_max_rad_s"] == pytest.approx(2.10, rel=0.1)
    assert got["yaw_rate_max_rad_s"] == pytest.approx(2.10, rel=0.1)
    assert got["lateral_accel_max_m_s2"] == pytest.approx(4.60, rel=0.1)
    assert got["speed_max_m_s"] == pytest.approx(3.0, rel=0.05)
    # at the highest rate the autopilot accepts, said
    assert got["telemetry_rate_hz"] == 40.0
    assert "TELEMETRY RATE: the autopilot refused 50 Hz" in stderr


def test_identify_prints_a_vehicle_block_a_mission_accepts(tmp_path: Path) -> None:
    world = world_file(tmp_path, "vehicle: {preset: ardupilot-rover}\n")
    with sitl("--world", str(world), "--lockstep") as s:
        pilot = connect(s.tcp(), source_system=250)
        assert set_mode(pilot, GUIDED) == 0 and arm(pilot) == 0
        r = identify(s.tcp())
        pilot.close()
    assert r.returncode == 0, r.stderr[-3000:]
    base = (ROOT / "configs" / "rover_path_following.yaml").read_text()
    base = base.split("\nvehicle:")[0] + "\n" + "guidance: {k: 1.5, c: 2*sqrt(1.5)}\n"
    pasted = tmp_path / "pasted.yaml"
    pasted.write_text(base + r.stdout)
    m = mission.load(pasted)
    assert m.vehicle.inner_loop.yaw_dead_time_s == pytest.approx(0.1, rel=0.2)
    guidance.build(m)  # and it builds


def test_identify_refuses_to_move_a_vehicle_the_pilot_has_not_put_in_guided(
    tmp_path: Path,
) -> None:
    quiet = "estimate: {position_noise_m: 0, velocity_noise_m_s: 0}"
    world = world_file(tmp_path, f"vehicle: {{preset: ardupilot-rover, {quiet}}}\n")
    with sitl("--world", str(world)) as s:
        pilot = connect(s.tcp(), source_system=250)
        r = identify(s.tcp(), "--wait", "2")
        p = pilot.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
        hb = pilot.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        pilot.close()
    assert r.returncode == 1
    assert "refusing to move" in r.stderr and "GUIDED" in r.stderr
    assert "waiting up to 2 s for the pilot" in r.stderr
    assert r.stdout == ""
    assert p is not None and abs(p.vx) + abs(p.vy) == 0.0
    assert hb is not None and hb.custom_mode != GUIDED  # it asked for nothing


def test_identify_stops_and_prints_nothing_when_the_pilot_leaves_guided(tmp_path: Path) -> None:
    world = world_file(tmp_path, "vehicle: {preset: ardupilot-rover}\n")
    with sitl("--world", str(world), "--speedup", "4") as s:
        pilot = connect(s.tcp(), source_system=250)
        assert set_mode(pilot, GUIDED) == 0 and arm(pilot) == 0
        proc = cli_process("identify", "--connect", s.tcp())
        moving = None
        for _ in range(400):
            p = pilot.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            if p is not None and abs(p.vx) + abs(p.vy) > 1.0:
                moving = p
                break
        assert moving is not None, "identify never moved the vehicle"
        assert set_mode(pilot, 4) == 0  # HOLD
        out, err = proc.communicate(timeout=60)
        pilot.close()
    assert proc.returncode == 3
    assert "left GUIDED" in err and "no result" in err
    assert out == ""


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--connect", "bogus:1"), "--connect"),
        (("--connect", "tcp:127.0.0.1:9", "--speed-low", "3", "--speed-high", "2"), "--speed-high"),
        (("--connect", "tcp:127.0.0.1:9", "--yaw-rate", "0"), "--yaw-rate"),
        (("--connect", "tcp:127.0.0.1:9", "--rate", "5"), "--rate"),
        (("--connect", "tcp:127.0.0.1:9", "--wait", "-1"), "--wait"),
    ],
)
def test_identify_bad_arguments_are_one_line_exit_2(args: tuple[str, ...], words: str) -> None:
    r = cli("identify", *args, timeout_s=60.0)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and words in r.stderr
    assert r.stdout == ""


def test_identify_waits_for_the_pilot_then_runs(tmp_path: Path) -> None:
    world = world_file(tmp_path, "vehicle: {preset: ardupilot-rover}\n")
    with sitl("--world", str(world), "--lockstep") as s:
        pilot = connect(s.tcp(), source_system=250)
        proc = cli_process("identify", "--connect", s.tcp(), "--json")
        time.sleep(4.0)  # identify is up and waiting
        assert proc.poll() is None
        assert set_mode(pilot, GUIDED) == 0 and arm(pilot) == 0  # the pilot, a while later
        out, err = proc.communicate(timeout=240)
        pilot.close()
    assert proc.returncode == 0, err[-3000:]
    assert "waiting up to 30 s for the pilot" in err
    assert json.loads(out)["yaw_dead_time_s"] == pytest.approx(0.1, rel=0.2)
