"""Does the vehicle do what it is told, and what does its autopilot allow? The control-authority
monitor, the autopilot limits read from parameters, the PX4 bearing form and the honest
outcome of a run, as closed-form scenarios (no sockets: tests/test_px4.py has them live)."""

from __future__ import annotations

import math
import struct
from types import SimpleNamespace

import numpy as np
import pytest

from vfmav import cli, metrics
from vfmav.mavlink import codec as mc
from vfmav.mavlink.autopilot import (
    ARDUPILOT,
    PX4,
    AutopilotLimits,
    ardupilot_limits,
    px4_limits,
)
from vfmav.monitor import Monitor, Verdict

RATE_HZ = 25.0


def drive(
    monitor: Monitor,
    seconds: float,
    yaw_cmd: object,
    yaw_meas: object,
    speed_cmd: object = 3.0,
    speed_meas: object = 3.0,
    t0: float = 0.0,
) -> list[tuple[float, Verdict]]:
    """Feed the monitor at 25 Hz; each argument is a number or a function of time."""

    def at(f: object, t: float) -> float:
        return float(f(t)) if callable(f) else float(f)  # type: ignore[arg-type]

    out = []
    for i in range(round(seconds * RATE_HZ)):
        t = t0 + i / RATE_HZ
        for v in monitor.update(
            t, at(speed_cmd, t), at(yaw_cmd, t), at(speed_meas, t), at(yaw_meas, t)
        ):
            out.append((t, v))
    return out


# -- the monitor ---------------------------------------------------------------------------
def test_a_vehicle_that_ignores_the_yaw_rate_is_not_following_within_the_window() -> None:
    # GIVEN a steady 0.3 rad/s turn commanded, WHEN the vehicle drives straight (PX4's rover
    # fed a yaw rate it ignores)
    mon = Monitor(3.0, AutopilotLimits())
    verdicts = drive(mon, 10.0, 0.3, 0.0)
    # THEN the yaw channel is declared not following once, within 3 s, and only it
    assert [(v.channel, v.following) for _, v in verdicts] == [("yaw rate", False)]
    t, v = verdicts[0]
    assert t <= 3.0
    assert v.commanded == pytest.approx(0.3, rel=0.25) and v.achieved == 0.0  # smoothed
    assert "0%" in v.describe()


def test_turning_the_wrong_way_is_not_following() -> None:
    mon = Monitor(3.0, AutopilotLimits())
    verdicts = drive(mon, 6.0, 0.2, -0.2)
    assert [(v.channel, v.following) for _, v in verdicts] == [("yaw rate", False)]


def test_a_lagging_short_noisy_yaw_loop_is_following() -> None:
    # GIVEN ArduPilot-like inner loops: a 0.2 s dead time, 85% of the rate, and commands
    # jittering +-0.1 rad/s from step to step on a slow 0.15 rad/s sine
    rng = np.random.default_rng(3)
    jitter = {round(i): rng.normal(0.0, 0.1) for i in range(0, 1000)}

    def cmd(t: float) -> float:
        return 0.15 * math.sin(2 * math.pi * t / 20.0) + jitter[round(t * RATE_HZ)]

    def meas(t: float) -> float:
        return 0.85 * 0.15 * math.sin(2 * math.pi * (t - 0.2) / 20.0)

    mon = Monitor(3.0, AutopilotLimits())
    # THEN it never fires
    assert drive(mon, 39.0, cmd, meas) == []


def test_a_small_yaw_rate_says_nothing_either_way() -> None:
    mon = Monitor(3.0, AutopilotLimits())
    assert drive(mon, 10.0, 0.5 * 0.05, 0.0) == []  # below the 0.05 rad/s floor


def test_a_car_at_standstill_asked_to_turn_is_limited_not_disobedient() -> None:
    # a car-like rover (least turn radius 0.9 m) cannot turn without speed
    car = AutopilotLimits(turn_radius_min_m=0.9, skid_steer=False)
    assert drive(Monitor(3.0, car), 10.0, 1.0, 0.0, speed_cmd=0.0, speed_meas=0.0) == []
    # the same command to a vehicle that can pivot is not followed
    skid = AutopilotLimits(turn_radius_min_m=0.9, skid_steer=True)
    verdicts = drive(Monitor(3.0, skid), 10.0, 1.0, 0.0, speed_cmd=0.0, speed_meas=0.0)
    assert [v.channel for _, v in verdicts] == ["yaw rate"]


def test_a_yaw_rate_beyond_the_lateral_acceleration_limit_is_judged_at_the_limit() -> None:
    # 0.6 g at 5 m/s allows 1.18 rad/s; asked for 2 rad/s, the vehicle turns 1.0
    lim = AutopilotLimits(lateral_accel_max_m_s2=0.6 * 9.80665)
    assert lim.yaw_rate_possible(5.0) == pytest.approx(1.177, abs=1e-3)
    assert drive(Monitor(3.0, lim), 10.0, 2.0, 1.0, speed_cmd=5.0, speed_meas=5.0) == []
    # without the limit known, turning a third of what is asked is not following
    verdicts = drive(Monitor(3.0, AutopilotLimits()), 10.0, 2.0, 0.6, 5.0, 5.0)
    assert [v.channel for _, v in verdicts] == ["yaw rate"]


def test_the_yaw_channel_recovers_with_hysteresis() -> None:
    mon = Monitor(3.0, AutopilotLimits())
    first = drive(mon, 6.0, 0.3, 0.0)
    assert [v.following for _, v in first] == [False]
    # at 55% of the rate (above the 40% threshold, below the 70% to recover) it stays failing
    assert drive(mon, 6.0, 0.3, 0.55 * 0.3, t0=6.0) == []
    back = drive(mon, 6.0, 0.3, 0.3, t0=12.0)
    assert [v.following for _, v in back] == [True]
    assert mon.episodes["yaw rate"] == 1


def test_a_speed_the_vehicle_cannot_reach_is_not_following_unless_the_cap_is_known() -> None:
    # GIVEN 7 m/s commanded and a vehicle held at 5 m/s (ArduPilot's WP_SPEED)
    verdicts = drive(Monitor(3.0, AutopilotLimits()), 8.0, 0.0, 0.0, 7.0, 5.0)
    # THEN the speed channel is not following, naming both figures
    assert [(v.channel, v.following) for _, v in verdicts] == [("speed", False)]
    assert "7.00 m/s" in verdicts[0][1].describe() and "5.00 m/s" in verdicts[0][1].describe()
    # WHEN the cap is known, 5 m/s is what the vehicle may do: it follows
    capped = AutopilotLimits(speed_max_m_s=5.0)
    assert drive(Monitor(3.0, capped), 8.0, 0.0, 0.0, 7.0, 5.0) == []


def test_accelerating_toward_the_command_at_its_limit_is_following() -> None:
    # 0 -> 7 m/s commanded at once, the vehicle ramps at 1 m/s^2: a gap of metres for seconds
    def meas(t: float) -> float:
        return min(7.0, 1.0 * t)

    assert drive(Monitor(3.0, AutopilotLimits()), 10.0, 0.0, 0.0, 7.0, meas) == []


def test_the_monitor_forgets_its_window_on_reset() -> None:
    mon = Monitor(3.0, AutopilotLimits())
    drive(mon, 2.5, 0.3, 0.0)
    mon.reset()  # a pause: the pilot had the vehicle
    assert drive(mon, 2.5, 0.3, 0.0, t0=10.0) == []  # not a full window since


# -- what the autopilot allows --------------------------------------------------------------
def test_ardupilot_limits_from_its_parameters() -> None:
    car = ardupilot_limits(
        {
            "WP_SPEED": 5.0,
            "ATC_ACCEL_MAX": 1.0,
            "ATC_TURN_MAX_G": 0.6,
            "TURN_RADIUS": 0.9,
            "SERVO1_FUNCTION": 26.0,
            "SERVO3_FUNCTION": 70.0,
        }
    )
    assert car.speed_max_m_s == 5.0 and car.accel_max_m_s2 == 1.0
    assert car.lateral_accel_max_m_s2 == pytest.approx(5.884, abs=1e-3)
    assert car.skid_steer is False and car.turn_radius_min_m == 0.9
    assert car.yaw_rate_possible(0.0) == 0.0  # a car does not turn where it stands
    assert car.yaw_rate_possible(0.1) == 0.0  # nor creeping at the speed of velocity noise
    assert car.yaw_rate_possible(0.9) == pytest.approx(1.0)
    assert "WP_SPEED 5" in car.describe() and "car-like" in car.describe()
    skid = ardupilot_limits({"WP_SPEED": 3.0, "SERVO1_FUNCTION": 73.0, "SERVO3_FUNCTION": 74.0})
    assert skid.skid_steer is True and skid.yaw_rate_possible(0.0) == math.inf
    # 0 means "no limit" in ArduPilot's parameters; a missing one is unknown
    assert ardupilot_limits({"ATC_ACCEL_MAX": 0.0}).accel_max_m_s2 is None
    assert ardupilot_limits({}).skid_steer is None


def test_px4_limits_from_its_parameters() -> None:
    lim = px4_limits(
        {
            "RO_SPEED_LIM": 3.0,
            "RO_ACCEL_LIM": 3.0,
            "RO_YAW_RATE_LIM": 180.0,
            "RO_YAW_P": 5.0,
            "RA_WHEEL_BASE": 0.321,
            "RA_MAX_STR_ANG": 0.5236,
        }
    )
    assert lim.speed_max_m_s == 3.0
    assert lim.yaw_rate_max_rad_s == pytest.approx(math.pi)
    assert lim.turn_radius_min_m == pytest.approx(0.321 / math.tan(0.5236))
    assert lim.yaw_p == 5.0
    # a 25 Hz pose stream: 1 / RO_YAW_P plus half a period
    assert PX4.bearing_horizon_s(lim, 1 / 25) == pytest.approx(0.22)
    assert PX4.bearing_horizon_s(AutopilotLimits(), 0.0) == pytest.approx(0.2)  # default gain


def test_profiles_name_the_modes_they_command() -> None:
    assert PX4.mode_name(PX4.guided_mode) == "OFFBOARD"
    assert PX4.mode_name(PX4.hold_mode) == "AUTO.LOITER"
    assert PX4.set_mode_params(PX4.hold_mode) == (1.0, 4.0, 3.0)
    assert ARDUPILOT.setpoint_form == "yaw-rate" and PX4.setpoint_form == "bearing"


# -- the MAVLink edge ----------------------------------------------------------------------
def test_bearing_setpoint_bytes_carry_a_velocity_only() -> None:
    out = mc.Codec(1, 191)
    msg = mc.setpoint_body_bearing(out, 1234, 1, 1, 2.0, math.radians(30.0))
    data = out.encode(msg)
    (back,) = mc.Codec(0, 0).feed(data)
    assert back.coordinate_frame == mc.MAV_FRAME_BODY_NED
    assert back.type_mask == 3527  # position, acceleration, yaw and yaw rate ignored
    assert not back.type_mask & mc.TYPE_MASK_VELOCITY_IGNORE  # PX4 drops it if any is set
    assert (back.vx, back.vy, back.vz) == pytest.approx((math.sqrt(3.0), 1.0, 0.0), abs=1e-6)
    assert back.yaw_rate == 0.0


def test_param_values_as_each_autopilot_encodes_integers() -> None:
    codec = mc.Codec(1, 1)
    as_float = codec.mav.param_value_encode(
        b"SERVO1_FUNCTION", 73.0, mc.mav.MAV_PARAM_TYPE_INT16, 10, 0
    )
    assert mc.param_value(as_float, bytewise=False) == 73.0  # ArduPilot: a C cast
    raw = struct.unpack("<f", struct.pack("<i", 10045))[0]  # PX4: the int's bytes
    bytewise = codec.mav.param_value_encode(
        b"SYS_AUTOSTART", raw, mc.mav.MAV_PARAM_TYPE_INT32, 10, 0
    )
    (wire,) = mc.Codec(0, 0).feed(codec.encode(bytewise))
    assert mc.param_value(wire, bytewise=True) == 10045.0
    assert mc.param_id(wire.param_id) == "SYS_AUTOSTART"
    real = codec.mav.param_value_encode(b"RO_YAW_P", 5.0, mc.mav.MAV_PARAM_TYPE_REAL32, 10, 0)
    assert mc.param_value(real, bytewise=True) == 5.0


# -- the outcome ---------------------------------------------------------------------------
def outcome(err: list[float], avoiding: list[bool] | None = None) -> dict[str, object]:
    t = np.arange(len(err), dtype=float)
    e = np.array(err)
    av = np.array(avoiding) if avoiding is not None else None
    return metrics.on_track(t, e, e, 1.0, av)


def test_a_run_that_reaches_its_reference_and_stays_on_it_is_on_track() -> None:
    # starts 500 m off (the paper's line), reaches the reference at t = 3, stays
    r = outcome([500.0, 100.0, 5.0, 0.5, 0.2, 0.1, 0.1])
    assert r["on_track"] is True and r["acquired_s"] == 3.0
    assert r["rms_cross_track_acquired_m"] == pytest.approx(math.sqrt((0.25 + 0.04 + 0.02) / 4))


def test_a_run_that_never_gets_there_or_leaves_again_is_off_track() -> None:
    assert outcome([5.0, 4.0, 3.0, 2.0])["on_track"] is False  # never within 1 m
    assert outcome([0.1, 0.2, 0.5, 2.0])["on_track"] is False  # ends 2 m off
    # on it for 20 steps, then 2 m off at the end: the RMS (0.45 m) passes, the end does not
    late = outcome([0.1] * 20 + [2.0])
    assert late["on_track"] is False and late["rms_cross_track_acquired_m"] < 0.5
    # ends within 1 m, but wandered 2-3 m off on the way: the RMS says so
    wander = outcome([0.1, 3.0, 3.0, 3.0, 2.0, 0.5])
    assert wander["on_track"] is False and wander["rms_cross_track_acquired_m"] > 1.0


def test_a_channel_not_followed_ends_with_exit_4_even_on_track(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # GIVEN a mission complete and on its reference, but the speed channel not followed
    done = {"on_track": True, "tolerance_m": 1.0}
    ran = SimpleNamespace(exit_reason="mission complete", blocked=None, not_following=["speed"])
    # THEN the exit status is 4 and the last line says which channel, not "off track"
    assert cli.outcome(ran, done) == cli.EXIT_OFF_TRACK
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "NOT FOLLOWING: the vehicle did not follow the speed" in last
    assert "OFF TRACK" not in last
    # AND followed, the same run ends 0 and says nothing
    ran.not_following = []
    assert cli.outcome(ran, done) == 0 and capsys.readouterr().err == ""


def test_a_swerve_round_an_obstacle_is_not_losing_the_track() -> None:
    err = [0.1, 0.1, 3.0, 6.0, 6.0, 4.0, 2.0, 0.5, 0.1]
    pushed = [False, False, True, True, True, False, False, False, False]
    assert outcome(err)["on_track"] is False
    r = outcome(err, pushed)  # out from the first push until back within 1 m
    assert r["on_track"] is True and r["rms_cross_track_acquired_m"] < 0.5


def test_a_speed_loop_running_a_third_fast_is_mistuned_one_at_its_own_speed_is_not() -> None:
    # PX4's SIH rover ran 2.06 m/s when 1.48 was commanded: not called disobedient
    assert drive(Monitor(3.0, AutopilotLimits()), 8.0, 0.0, 0.0, 1.48, 2.06) == []
    # a vehicle driving at 5 m/s whatever it is told (2 m/s) is
    verdicts = drive(Monitor(3.0, AutopilotLimits()), 8.0, 0.0, 0.0, 2.0, 5.0)
    assert [(v.channel, v.following) for _, v in verdicts] == [("speed", False)]


def test_a_command_flipping_faster_than_the_yaw_loop_may_slew_is_not_disobedience() -> None:
    # GIVEN a command flipping between +-1.2 rad/s every 0.6 s (an obstacle's side changing)
    # and a vehicle whose yaw rate slews at 2.09 rad/s^2 (ATC_STR_ACC_MAX 120) 0.1 s late
    slew = math.radians(120.0)

    def cmd(t: float) -> float:
        return 1.2 if int(t / 0.6) % 2 == 0 else -1.2

    state = {"w": 0.0}

    def meas(t: float) -> float:
        target = cmd(max(0.0, t - 0.1))
        step = slew / RATE_HZ
        state["w"] += max(-step, min(step, target - state["w"]))
        return state["w"]

    known = AutopilotLimits(yaw_accel_max_rad_s2=slew)
    assert drive(Monitor(3.0, known, yaw_lag_s=0.15), 12.0, cmd, meas) == []
    # not knowing the slew limit, the same vehicle looks as if it did not follow
    state["w"] = 0.0
    verdicts = drive(Monitor(3.0, AutopilotLimits(), yaw_lag_s=0.15), 12.0, cmd, meas)
    assert [v.channel for _, v in verdicts][:1] == ["yaw rate"]
