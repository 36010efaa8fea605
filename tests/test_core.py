"""The service's state machine without sockets: real MAVLink messages (pymavlink's codec,
encoded and decoded) go into the telemetry, events into the core, and what comes out is
its actions."""

from __future__ import annotations

import logging
import math
from typing import Any

import pytest
from conftest import config

from vfmav.geo import Home
from vfmav.guidance import build
from vfmav.mavlink import codec as mc
from vfmav.mavlink.autopilot import ARDUPILOT, PX4, AutopilotLimits
from vfmav.mavlink.telemetry import Telemetry
from vfmav.mission import load
from vfmav.service.core import (
    STOP_SETPOINTS,
    Command,
    Finish,
    Latch,
    Phase,
    Say,
    ServiceCore,
    Setpoint,
    Timesync,
)

GUIDED, HOLD = ARDUPILOT.guided_mode, ARDUPILOT.hold_mode
STALE_S = 0.5
PERIOD_S = 0.02


class Rig:
    """An autopilot made of messages, a telemetry and a core, on a clock of our own."""

    def __init__(self, overrides: tuple[str, ...] = ()) -> None:
        mission = load(config("paper_line"), list(overrides))
        self.scenario = build(mission)
        self.tel = Telemetry()
        self.core = ServiceCore(self.scenario, self.tel, STALE_S)
        self.core.profile = ARDUPILOT
        self.ap = mc.Codec(1, 1)
        self.rx = mc.Codec(0, 0)
        self.t_s = 100.0  # autopilot time (a restart sends it back to near 0)
        self.wall = 100.0
        self.heartbeat(HOLD, armed=False)
        self.core.begin(self.scenario, AutopilotLimits(), PERIOD_S)
        self.core.enter(Phase.READY)
        self.x = 0.0

    def feed(self, msg: Any) -> None:
        (decoded,) = self.rx.feed(self.ap.encode(msg))  # through the wire format
        self.tel.accept(decoded)
        if self.tel.restarted:  # as the shell does after every message
            self.tel.restarted = False
            self.core.restart()

    def heartbeat(self, mode: int, armed: bool) -> None:
        flags = mc.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mc.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        )
        m = self.ap.mav
        self.feed(m.heartbeat_encode(mc.MAV_TYPE_GROUND_ROVER, 3, flags, mode, 4))

    def pose(self, advance: bool = True) -> list[Any]:
        """One pose frame (ATTITUDE then LOCAL_POSITION_NED) a period on; its actions (a
        frame that makes no pose, the first after a restart, has only the restart's)."""
        if advance:
            self.t_s += PERIOD_S
            self.wall += PERIOD_S
            self.x += 5.0 * PERIOD_S
        ms = mc.s_to_ms(self.t_s)
        m = self.ap.mav
        self.feed(m.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        before = self.tel.counters.poses
        self.feed(m.local_position_ned_encode(ms, self.x, 0.0, 0.0, 5.0, 0.0, 0.0))
        if self.tel.counters.poses == before + 1:
            assert self.tel.pose is not None
            self.core.pose(self.tel.pose, self.wall)
        return self.drain()

    def drain(self) -> list[Any]:
        out, self.core.actions = self.core.actions, []
        return [a for a in out if not isinstance(a, Timesync)]


def setpoints(actions: list[Any]) -> list[Setpoint]:
    return [a for a in actions if isinstance(a, Setpoint)]


def said(actions: list[Any], level: int = logging.DEBUG) -> list[str]:
    return [a.text for a in actions if isinstance(a, Say) and a.level >= level]


def engaged(rig: Rig) -> Rig:
    rig.heartbeat(GUIDED, armed=True)
    return rig


def test_before_the_vehicle_is_engaged_each_pose_gets_a_stop_and_no_mission() -> None:
    rig = Rig()
    for _ in range(5):
        (sp,) = setpoints(rig.pose())
        assert (sp.speed_m_s, sp.yaw_rate_rad_s, sp.step) == (0.0, 0.0, None)
    assert rig.core.mission_t0 is None and rig.core.phase is Phase.READY
    assert rig.core.deadline() is None  # nothing to watch yet


def test_engaged_it_starts_the_mission_and_guides_every_pose() -> None:
    rig = engaged(Rig())
    first = rig.pose()
    assert any("starts" in s for s in said(first))
    for _ in range(10):
        (sp,) = setpoints(rig.pose())
        assert sp.step is not None and sp.speed_m_s > 0.0
    assert rig.core.phase is Phase.ACTIVE
    assert rig.core.mission_t == pytest.approx(10 * PERIOD_S)
    assert rig.core.counters.steps == 11


def test_anchored_at_the_start_the_mission_turns_and_moves_with_the_vehicle() -> None:
    # GIVEN a mission that starts at (500, 0) facing north, anchored at the start, and a
    # vehicle at N 20 E 30 facing east (+90 degrees: the mission turns a quarter right)
    rig = engaged(Rig(("service.anchor=start",)))
    m = rig.ap.mav

    def pose_at(north: float, east: float, vn: float, ve: float) -> list[Setpoint]:
        rig.t_s += PERIOD_S
        rig.wall += PERIOD_S
        ms = mc.s_to_ms(rig.t_s)
        rig.feed(m.attitude_encode(ms, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0))
        rig.feed(m.local_position_ned_encode(ms, north, east, 0.0, vn, ve, 0.0))
        assert rig.tel.pose is not None
        rig.core.pose(rig.tel.pose, rig.wall)
        return setpoints(rig.drain())

    (first,) = pose_at(20.0, 30.0, 0.0, 5.0)
    # WHEN it has gone 10 m along its nose (east) and drifts 1 m/s to its right (south)
    (later,) = pose_at(20.0, 40.0, -1.0, 5.0)
    # THEN the guidance sees it where the mission starts, then 10 m along the mission's
    # heading (north), facing north, its drift to its right in the mission (east)
    assert first.state is not None and later.state is not None
    near = {"abs": 1e-5}  # ATTITUDE carries a float32 yaw
    assert (first.state.x_m, first.state.y_m) == (pytest.approx(500.0), pytest.approx(0.0, **near))
    assert (later.state.x_m, later.state.y_m) == (pytest.approx(510.0), pytest.approx(0.0, **near))
    assert later.state.heading_rad == pytest.approx(0.0, **near)
    assert later.state.course_rad == pytest.approx(math.atan2(1.0, 5.0), **near)


def test_leaving_guided_pauses_and_the_mission_clock_stands_still() -> None:
    rig = engaged(Rig())
    for _ in range(10):
        rig.pose()
    t_paused = rig.core.mission_t
    rig.heartbeat(HOLD, armed=True)
    actions = rig.pose()
    assert setpoints(actions) == []  # ArduPilot: nothing while the pilot has it
    assert any("paused" in s for s in said(actions, logging.WARNING))
    for _ in range(50):  # a second in HOLD
        assert setpoints(rig.pose()) == []
    assert rig.core.deadline() is None  # paused: a quiet link is no fault
    engaged(rig)
    actions = rig.pose()
    assert any("resumes" in s for s in said(actions))
    # the clock went on from where it stood, not by the second spent in HOLD
    assert rig.core.mission_t == pytest.approx(t_paused + PERIOD_S)
    assert rig.core.counters.pauses == 1


def test_a_stale_pose_stops_the_vehicle_asks_for_the_failsafe_and_latches() -> None:
    rig = engaged(Rig())
    for _ in range(5):
        rig.pose()
    deadline = rig.core.deadline()
    assert deadline == pytest.approx(rig.wall + STALE_S, rel=1e-3)
    rig.core.tick(deadline - 0.01)  # early: nothing
    assert rig.drain() == []
    rig.core.tick(deadline + 0.01)
    actions = rig.drain()
    stops = setpoints(actions)
    assert len(stops) == STOP_SETPOINTS and all(s.speed_m_s == 0.0 for s in stops)
    assert Command("failsafe") in actions
    assert any("POSE STALE" in s for s in said(actions, logging.ERROR))
    assert rig.core.latch is Latch.LATCHED and rig.core.deadline() is None
    # fresh poses while still in GUIDED: the latch holds, no setpoint
    rig.wall += 1.0
    assert setpoints(rig.pose()) == []
    # the failsafe mode shows, then the pilot (or the service) puts it back in GUIDED
    rig.heartbeat(HOLD, armed=True)
    rig.pose()
    assert rig.core.latch is Latch.RELEASED
    engaged(rig)
    actions = rig.pose()
    assert rig.core.latch is Latch.OFF
    assert any("guidance resumes" in s for s in said(actions))
    assert setpoints(actions)[0].step is not None


def test_after_a_failsafe_the_service_asks_to_engage_once_the_pose_is_healthy() -> None:
    rig = engaged(Rig())
    rig.core.may_engage = True
    for _ in range(5):
        rig.pose()
    rig.core.tick(rig.wall + 1.0)
    rig.drain()
    rig.core.failsafe_answered()  # after_failsafe: resume (the mission's default)
    assert rig.core.need_engage
    rig.heartbeat(HOLD, armed=True)
    asked = []
    for _ in range(70):  # 1.4 s of healthy poses
        asked += [a for a in rig.pose() if isinstance(a, Command)]
    assert asked == [Command("engage")]  # once, after a second of them


def test_recovery_waits_for_a_second_of_poses_after_the_gap_not_before_it() -> None:
    rig = engaged(Rig())
    rig.core.may_engage = True
    for _ in range(150):  # 3 s of history
        rig.pose()
    rig.t_s += 0.6  # the stream stops for 0.6 s: stale
    rig.wall += 0.6
    rig.core.tick(rig.wall)
    rig.drain()
    rig.core.failsafe_answered()
    rig.heartbeat(HOLD, armed=True)
    asked_at = []
    for i in range(80):
        if any(isinstance(a, Command) for a in rig.pose()):
            asked_at.append(i)
    assert len(asked_at) == 1
    assert asked_at[0] * PERIOD_S >= 1.0 - 1e-9  # a second after the stream came back


def _failed_safe(rig: Rig) -> None:
    """A few poses of guidance, then a stale-pose fail-safe, its mode request answered."""
    for _ in range(5):
        rig.pose()
    rig.core.tick(rig.wall + 1.0)
    rig.drain()
    rig.core.failsafe_answered()


def test_after_a_failsafe_a_pilot_who_took_the_vehicle_keeps_it() -> None:
    # GIVEN --set-mode and after_failsafe: resume, a stale-pose fail-safe (HOLD asked for)
    rig = engaged(Rig())
    rig.core.may_engage = True
    _failed_safe(rig)
    # WHEN the pilot switches to MANUAL, and the pose is healthy for more than a second
    rig.heartbeat(ARDUPILOT.manual_mode, armed=True)
    actions = [a for _ in range(70) for a in rig.pose()]
    # THEN no mode is asked for: the service says the pilot has it
    assert [a for a in actions if isinstance(a, Command)] == []
    assert any("the pilot has it" in s for s in said(actions, logging.WARNING))
    # and guidance resumes when the pilot puts it in GUIDED again
    engaged(rig)
    assert setpoints(rig.pose())[0].step is not None


@pytest.mark.parametrize("after", ["wait", "resume"])
def test_with_failsafe_none_wait_waits_for_the_pilot_and_resume_does_not(after: str) -> None:
    # GIVEN failsafe_mode NONE (no mode change asked for: the vehicle stays in GUIDED)
    rig = engaged(Rig(("service.failsafe_mode=NONE", f"service.after_failsafe={after}")))
    _failed_safe(rig)
    # WHEN fresh poses come again, the vehicle still in GUIDED
    guided = [sp for _ in range(25) for sp in setpoints(rig.pose()) if sp.step is not None]
    # THEN resume: guidance resumes; wait: nothing until the pilot leaves GUIDED and comes back
    assert bool(guided) is (after == "resume")
    if after == "wait":
        rig.heartbeat(ARDUPILOT.manual_mode, armed=True)
        rig.pose()
        engaged(rig)
        assert setpoints(rig.pose())[0].step is not None


def test_a_slow_loop_while_the_pilot_has_the_vehicle_asks_for_no_mode() -> None:
    rig = engaged(Rig())
    for _ in range(5):
        rig.pose()
    rig.heartbeat(ARDUPILOT.manual_mode, armed=True)
    rig.pose()  # paused: the pilot has it
    rig.drain()
    rig.core.loop_delay(rig.scenario.mission.service.loop_delay_max_s + 0.1, rig.wall)
    actions = rig.drain()
    assert Command("failsafe") not in actions and setpoints(actions) == []


def test_a_fault_stops_the_vehicle_asks_for_the_failsafe_and_ends_the_run() -> None:
    rig = engaged(Rig())
    for _ in range(5):
        rig.pose()
    rig.core.fault("ZeroDivisionError: a bug")
    actions = rig.drain()
    stops = setpoints(actions)
    assert len(stops) == STOP_SETPOINTS and all(s.speed_m_s == 0.0 for s in stops)
    assert Command("failsafe") in actions
    assert any("GUIDANCE ERROR: ZeroDivisionError" in s for s in said(actions, logging.ERROR))
    (finish,) = [a for a in actions if isinstance(a, Finish)]
    assert "aborted" in finish.reason and rig.core.done


def test_only_the_answers_to_our_own_timesync_requests_measure_the_loop() -> None:
    rig = engaged(Rig())
    rig.pose()
    ours = int(rig.t_s * 1e9)
    rig.tel.timesync_sent(ours)
    m = rig.ap.mav
    # another client's request answered on a shared link (3 s behind our clock): not ours
    rig.feed(m.timesync_encode(int((rig.t_s + 3.0) * 1e9), ours - 3_000_000_000))
    assert rig.tel.loop_delay_s is None
    assert not rig.tel.delay_fresh
    rig.feed(m.timesync_encode(ours + 40_000_000, ours))  # ours: 40 ms
    assert rig.tel.loop_delay_s == pytest.approx(0.04) and rig.tel.delay_fresh
    rig.feed(m.timesync_encode(ours + 900_000_000, ours))  # the same answer again: read once
    assert rig.tel.loop_delay_s == pytest.approx(0.04)


def test_the_origin_is_gps_global_origin_never_home_position() -> None:
    rig = Rig()
    m = rig.ap.mav
    lat, lon = -353632610, 1491652300
    # PX4 streams HOME_POSITION more often than GPS_GLOBAL_ORIGIN: it may come first
    north = round(50.0 / 111_319.5 * 1e7)  # about 50 m north of the origin
    rig.feed(m.home_position_encode(lat + north, lon, 0, 50.0, 0.0, 0.0, [1, 0, 0, 0], 0, 0, 0))
    assert rig.tel.home is None  # not the origin the local positions are about
    rig.feed(m.gps_global_origin_encode(lat, lon, 584_000))
    assert rig.tel.home is not None
    assert (rig.tel.home.lat_deg, rig.tel.home.lon_deg) == (lat / 1e7, lon / 1e7)
    rig.feed(m.home_position_encode(lat + north, lon, 0, 50.0, 0.0, 0.0, [1, 0, 0, 0], 0, 0, 0))
    assert rig.tel.home.lat_deg == lat / 1e7


def test_after_failsafe_abort_the_run_ends() -> None:
    rig = engaged(Rig(("service.after_failsafe=abort",)))
    rig.pose()
    rig.core.tick(rig.wall + 1.0)
    rig.drain()
    rig.core.failsafe_answered()
    (finish,) = [a for a in rig.drain() if isinstance(a, Finish)]
    assert "aborted" in finish.reason and rig.core.done


def test_a_loop_too_old_fails_safe_and_a_slow_one_warns_once() -> None:
    rig = engaged(Rig())
    rig.pose()
    svc = rig.scenario.mission.service
    rig.core.loop_delay(svc.loop_delay_warn_s + 0.01, rig.wall)
    rig.core.loop_delay(svc.loop_delay_warn_s + 0.01, rig.wall + 1.0)
    assert len(said(rig.drain(), logging.WARNING)) == 1
    rig.core.loop_delay(svc.loop_delay_max_s + 0.01, rig.wall + 2.0)
    actions = rig.drain()
    assert any("LOOP DELAY" in s for s in said(actions, logging.ERROR))
    assert Command("failsafe") in actions


def test_an_autopilot_restart_mid_mission_ends_the_run_by_default() -> None:
    rig = engaged(Rig())
    for _ in range(10):
        rig.pose()
    rig.t_s = 0.5  # its clock went back
    actions = rig.pose(advance=False)
    assert Command("cancel") in actions
    assert any("AUTOPILOT RESTARTED" in s for s in said(actions, logging.ERROR))
    assert any(isinstance(a, Finish) for a in actions)
    assert rig.core.exit_reason == "autopilot restarted: mission aborted"


def test_after_a_restart_with_resume_the_mission_clock_goes_on() -> None:
    rig = engaged(Rig(("service.after_restart=resume",)))
    rig.core.may_engage = True
    for _ in range(10):
        rig.pose()
    t_before = rig.core.mission_t
    rig.t_s = 0.5
    rig.pose(advance=False)
    assert rig.core.phase is Phase.READY and rig.core.need_engage
    rig.heartbeat(HOLD, armed=False)  # a restarted autopilot: disarmed
    commands = []
    for _ in range(60):
        commands += [a for a in rig.pose() if isinstance(a, Command)]
    assert commands == [Command("engage", reconfigure=True)]
    engaged(rig)
    actions = rig.pose()
    assert any("resumes at t" in s for s in said(actions))
    assert rig.core.mission_t == pytest.approx(t_before, abs=1e-9)


@pytest.mark.parametrize("anchor", ["origin", "start"])
def test_a_restart_that_moved_the_origin_moves_the_mission_frame_with_it(anchor: str) -> None:
    rig = engaged(Rig(("service.after_restart=resume", f"service.anchor={anchor}")))
    m = rig.ap.mav

    def state_at(north: float, east: float) -> Any:
        rig.t_s += PERIOD_S
        rig.wall += PERIOD_S
        ms = mc.s_to_ms(rig.t_s)
        rig.feed(m.attitude_encode(ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))
        rig.feed(m.local_position_ned_encode(ms, north, east, 0.0, 5.0, 0.0, 0.0))
        assert rig.tel.pose is not None
        rig.core.pose(rig.tel.pose, rig.wall)
        (sp,) = setpoints(rig.drain())
        assert sp.state is not None
        return sp.state

    for i in range(10):
        before = state_at(12.0 + 0.1 * i, 3.0)
    # GIVEN an autopilot that restarted with its new origin 30 m north and 5 m west of the old
    rig.t_s = 0.5
    rig.pose(advance=False)
    rig.core.shift_origin(30.0, -5.0)
    engaged(rig)  # in GUIDED and armed again
    # WHEN the vehicle, where it was, reports its position about the new origin
    after = state_at(12.9 - 30.0, 3.0 + 5.0)
    # THEN the guidance sees it where it was in the mission
    assert (after.x_m, after.y_m) == (pytest.approx(before.x_m), pytest.approx(before.y_m))
    assert after.heading_rad == pytest.approx(before.heading_rad)


def test_after_a_restart_no_guidance_until_the_new_origin_and_the_frame_follows_it() -> None:
    # GIVEN a mission about a known origin, and an autopilot that restarts mid-mission
    rig = engaged(Rig(("service.after_restart=resume",)))
    lat, lon = -35.363261, 149.165230
    rig.core.mission_origin = Home(lat, lon, 584.0)
    for _ in range(10):
        rig.pose()
    rig.t_s = 0.5
    actions = rig.pose(advance=False)
    assert Command("origin") in actions and rig.tel.home is None
    engaged(rig)
    # WHEN poses come and the new origin is not known yet: no guidance
    for _ in range(10):
        assert all(sp.step is None for sp in setpoints(rig.pose()))
    # THEN once the autopilot's new origin (30 m north) comes, on its own, the frame follows
    m = rig.ap.mav
    rig.feed(m.gps_global_origin_encode(round((lat + 30.0 / 111_319.5) * 1e7), round(lon * 1e7), 0))
    rig.x = 4.9 - 30.0  # the vehicle at N 5 in the old frame is at N -25 about the new origin
    actions = rig.pose()  # (a period on: 0.1 m on)
    assert any("with its origin 30.0 m away" in t for t in said(actions, logging.WARNING))
    (sp,) = setpoints(actions)
    assert sp.state is not None and sp.state.x_m == pytest.approx(5.0, abs=0.05)


def test_px4_still_in_offboard_after_a_failsafe_none_gets_a_stopped_stream() -> None:
    rig = Rig(("service.failsafe_mode=NONE", "service.after_failsafe=wait"))
    rig.core.profile = PX4
    rig.heartbeat(PX4.guided_mode, armed=True)
    _failed_safe(rig)
    for _ in range(10):  # latched, still in OFFBOARD: a stream of stops (PX4 needs one)
        (sp,) = setpoints(rig.pose())
        assert (sp.speed_m_s, sp.yaw_rate_rad_s, sp.step) == (0.0, 0.0, None)


def test_the_mission_ends_at_its_duration() -> None:
    rig = engaged(Rig(("sim.duration_s=0.5",)))
    finished = []
    for _ in range(40):
        finished += [a for a in rig.pose() if isinstance(a, Finish)]
        if finished:
            break
    assert finished == [Finish("mission complete")]
    assert rig.core.mission_t >= 0.5 - 1e-9
    assert math.isclose(rig.core.mission_t, 0.5, abs_tol=PERIOD_S)
