"""The guidance service end to end: the real SITL process, real sockets, pymavlink's codec."""

from __future__ import annotations

import math
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from conftest import config, metrics
from pymavlink import mavutil
from sitl_harness import (
    GUIDED,
    HOLD,
    MANUAL,
    arm,
    circle_mission,
    cli,
    cli_process,
    connect,
    demo,
    mav,
    recv,
    set_mode,
    sitl,
)

pytestmark = pytest.mark.e2e


def test_demo_path_following_over_mavlink() -> None:
    m = demo("paper_path_following")
    assert m["max_cross_track_m"] < 0.5
    assert m["duration_s"] == pytest.approx(90.0, abs=0.1)
    offline = metrics("paper_path_following")
    assert set(offline) <= set(m)  # the same keys as `vfmav sim`


def test_each_phase_is_said_when_it_begins_the_stop_too() -> None:
    r = cli("demo", str(config("paper_path_following")), "--lockstep")
    assert r.returncode == 0, r.stderr[-2000:]
    said = [ln.rsplit(": ", 1)[-1] for ln in r.stderr.splitlines() if ": phase " in ln]
    # the last one came with no message after it to carry it out, and was never said
    assert said == ["phase configure", "phase ready", "phase stopped"]


@pytest.mark.parametrize("name", ["paper_curve", "paper_circle"])
def test_demo_ends_where_the_offline_simulation_ends(name: str) -> None:
    live = demo(name)
    offline = metrics(name)
    assert live["final_tracking_error_m"] == pytest.approx(
        offline["final_tracking_error_m"], abs=0.5
    )


def test_demo_obstacle_seen_only_through_distance_sensor_messages() -> None:
    m = demo("paper_obstacle")
    assert m["collisions"] == 0
    assert m["min_obstacle_clearance_m"] >= 3.0
    assert m["final_tracking_error_m"] < 0.5


# -- service against a SITL started on its own --------------------------------------------
MISSION = circle_mission("e2e_circle", "stale_pose_s: 0.5")


@contextmanager
def service(conn: str, out: Path, *extra: str) -> Iterator[subprocess.Popen[str]]:
    mission = out / "mission.yaml"
    mission.write_text(MISSION)
    proc = cli_process("run", str(mission), "--connect", conn, "--out", str(out), *extra)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def wait_for(pred: Any, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def heartbeat_mode(gcs: Any) -> tuple[int, bool]:
    hb = recv(gcs, "HEARTBEAT", 5.0)
    assert hb is not None
    return int(hb.custom_mode), bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def until_moving(gcs: Any, timeout_s: float = 20.0) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        p = recv(gcs, "LOCAL_POSITION_NED", 2.0)
        if p is not None and math.hypot(p.vx, p.vy) > 2.0:
            return p
    raise AssertionError("the vehicle never moved")


def stop(proc: subprocess.Popen[str]) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    return proc.returncode, err


def tlog_messages(path: Path) -> list[Any]:
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            return out
        out.append(m)


def setpoints(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def test_pilot_leaving_guided_pauses_setpoints_and_sigterm_stops_and_holds(tmp_path: Path) -> None:
    with sitl("--speedup", "2") as s, service(s.tcp(), tmp_path, "--arm", "--set-mode") as svc:
        gcs = connect(s.tcp(), source_system=250)
        until_moving(gcs)
        # the pilot takes the vehicle out of GUIDED
        assert set_mode(gcs, HOLD) == mav.MAV_RESULT_ACCEPTED
        t_hold = time.time()
        time.sleep(2.0)
        t_back = time.time()
        assert set_mode(gcs, GUIDED) == mav.MAV_RESULT_ACCEPTED
        until_moving(gcs)
        code, err = stop(svc)
        assert code == 0, err[-2000:]
        mode, _ = heartbeat_mode(gcs)
        assert mode == HOLD  # SIGTERM: stop setpoint, then HOLD
        gcs.close()
    assert "guidance paused" in err
    sent = setpoints(tlog_messages(tmp_path / "e2e_circle.tlog"))
    # nothing was sent while the pilot had the vehicle in HOLD (a small margin for the
    # heartbeat that tells the service of the change)
    during = [m for m in sent if t_hold + 1.2 < m._timestamp < t_back]
    assert during == []
    assert any(m._timestamp > t_back for m in sent)
    last = sent[-1]
    assert (last.vx, last.yaw_rate) == (0.0, 0.0)  # the last word is a stop
    assert (tmp_path / "e2e_circle_vf.csv").exists()


def test_stopped_while_the_pilot_drives_it_the_vehicle_is_left_to_the_pilot(
    tmp_path: Path,
) -> None:
    with sitl("--speedup", "2") as s, service(s.tcp(), tmp_path, "--arm", "--set-mode") as svc:
        gcs = connect(s.tcp(), source_system=250)
        until_moving(gcs)
        # the pilot takes the vehicle (MANUAL), then the service is stopped (systemctl stop)
        assert set_mode(gcs, MANUAL) == mav.MAV_RESULT_ACCEPTED
        time.sleep(1.0)
        code, err = stop(svc)
        time.sleep(0.5)
        mode, armed = heartbeat_mode(gcs)
        gcs.close()
    assert code == 0, err[-2000:]
    assert (mode, armed) == (MANUAL, True)  # no HOLD asked for, not disarmed
    assert "the vehicle is in MANUAL, not GUIDED: left as the pilot has it" in err


def test_an_error_on_every_pose_stops_the_vehicle_and_ends_the_run(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import asyncio

    from vfmav import guidance, mission
    from vfmav.demo import InProcessSitl, sitl_command
    from vfmav.mavlink.link import endpoint
    from vfmav.service import GuidanceService, Options

    # GIVEN a law that fails on every step after 2 s of mission (a bug, a value it cannot take)
    step = guidance.Guidance.step

    def failing(self: Any, t: float, *args: Any, **kwargs: Any) -> Any:
        if t > 2.0:
            raise ZeroDivisionError("a bug in the law")
        return step(self, t, *args, **kwargs)

    monkeypatch.setattr(guidance.Guidance, "step", failing)
    path = str(config("paper_line"))

    async def run() -> tuple[GuidanceService, int]:
        sitl, conn = await InProcessSitl.start(sitl_command(path, [], True, 1.0, []))
        svc = GuidanceService(
            guidance.build(mission.load(path)),
            endpoint(conn),
            Options(autopilot="ardupilot", arm=True, set_mode=True),
        )
        try:
            await asyncio.wait_for(svc.run(), 60.0)
            return svc, sitl.server.ap.mode
        finally:
            await sitl.stop()

    with caplog.at_level("ERROR"):
        svc, mode = asyncio.run(run())
    # THEN the poses left unanswered for longer than a stale pose: a stop, HOLD, the run ends
    assert svc.exit_reason.startswith("guidance error") and "aborted" in svc.exit_reason
    assert "ZeroDivisionError: a bug in the law" in svc.exit_reason
    assert svc.core.counters.stale_stops == 1 and mode == HOLD
    assert svc.core.mission_t == pytest.approx(2.0, abs=0.05)  # the last step guided
    # the error said with its traceback once, then counted, not once a pose
    assert 1 <= len([r for r in caplog.records if r.exc_info]) <= 2


def test_stale_pose_stops_the_vehicle_and_asks_for_hold(tmp_path: Path) -> None:
    with sitl("--speedup", "1") as s, service(s.tcp(), tmp_path, "--arm", "--set-mode") as svc:
        gcs = connect(s.tcp(), source_system=250)
        until_moving(gcs)
        # the pose stream dies (the autopilot stops sending LOCAL_POSITION_NED)
        t_dead = time.time()
        gcs.mav.command_long_send(
            1,
            1,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            0,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            -1,
            0,
            0,
            0,
            0,
            0,
        )
        wait_for(lambda: heartbeat_mode(gcs)[0] == HOLD, 10.0, "HOLD after a stale pose")
        t_term = time.time()
        code, err = stop(svc)
        gcs.close()
    assert code == 0
    assert "POSE STALE" in err
    # the fail-safe's own stop: sent after the stream died and before SIGTERM (whose stop
    # setpoints, and the ones streamed before the mode request, do not count)
    msgs = setpoints(tlog_messages(tmp_path / "e2e_circle.tlog"))
    moving = [m for m in msgs if m._timestamp < t_dead and m.vx > 0.0]
    assert moving, "the vehicle was never commanded to move"
    after = [m for m in msgs if t_dead <= m._timestamp < t_term]
    first_stop = next((i for i, m in enumerate(after) if (m.vx, m.yaw_rate) == (0.0, 0.0)), None)
    assert first_stop is not None, "no stop setpoint when the pose went stale"
    assert all((m.vx, m.yaw_rate) == (0.0, 0.0) for m in after[first_stop:])


def test_a_second_system_sending_positions_is_ignored(tmp_path: Path) -> None:
    with sitl("--speedup", "2") as s, service(s.tcp(), tmp_path, "--arm", "--set-mode") as svc:
        gcs = connect(s.tcp(), source_system=250)
        until_moving(gcs)
        liar = mavutil.mavlink_connection(s.tcp(), source_system=42, source_component=1)
        for i in range(100):  # a far-away pose from system 42, routed to the service
            liar.mav.local_position_ned_send(10_000 + i, 5000.0, -5000.0, 0.0, 9.0, 9.0, 0.0)
            liar.mav.attitude_send(10_000 + i, 0, 0, 3.0, 0, 0, 0)
            time.sleep(0.01)
        time.sleep(0.5)
        code, err = stop(svc)
        liar.close()
        gcs.close()
    assert code == 0
    assert "ignoring LOCAL_POSITION_NED from system 42/1" in err
    rows = (tmp_path / "e2e_circle_vf.csv").read_text().splitlines()[1:]
    xs = [float(r.split(",")[1]) for r in rows]
    assert xs and max(abs(x) for x in xs) < 200.0  # never steered by the false pose


def test_without_flags_it_waits_for_the_pilot_then_guides(tmp_path: Path) -> None:
    with sitl("--speedup", "2") as s, service(s.tcp(), tmp_path) as svc:
        gcs = connect(s.tcp(), source_system=250)
        time.sleep(4.0)
        mode, armed = heartbeat_mode(gcs)
        assert mode != GUIDED and not armed  # it asked for nothing
        p = recv(gcs, "LOCAL_POSITION_NED")
        assert math.hypot(p.vx, p.vy) == 0.0
        assert set_mode(gcs, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(gcs) == mav.MAV_RESULT_ACCEPTED
        until_moving(gcs)
        code, err = stop(svc)
        gcs.close()
    assert code == 0
    assert "waiting for the pilot to switch the vehicle to GUIDED and arm it" in err


def test_a_vehicle_already_guided_is_not_taken_until_the_pilot_switches_it_back(
    tmp_path: Path,
) -> None:
    # GIVEN a vehicle left in GUIDED and armed (a service restarted after a crash)
    with sitl("--speedup", "2") as s:
        gcs = connect(s.tcp(), source_system=250)
        assert set_mode(gcs, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(gcs) == mav.MAV_RESULT_ACCEPTED
        # WHEN the service starts without --set-mode
        with service(s.tcp(), tmp_path) as svc:
            time.sleep(4.0)
            # THEN it does not drive it away
            p = recv(gcs, "LOCAL_POSITION_NED")
            assert p is not None and math.hypot(p.vx, p.vy) == 0.0
            # until the pilot switches it out of GUIDED and back
            assert set_mode(gcs, HOLD) == mav.MAV_RESULT_ACCEPTED
            time.sleep(1.5)
            assert set_mode(gcs, GUIDED) == mav.MAV_RESULT_ACCEPTED
            until_moving(gcs)
            code, err = stop(svc)
        gcs.close()
    assert code == 0, err[-2000:]
    assert "is in GUIDED and armed already: the mission starts when the pilot switches" in err


def test_bad_connection_string_is_one_line(tmp_path: Path) -> None:
    r = cli("run", str(config("paper_line")), "--connect", "bogus:1", timeout_s=60.0)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--connect" in r.stderr
