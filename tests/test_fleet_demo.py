"""``vfmav fleet-demo``: the fleet SITL and one service per vehicle over real loopback TCP, with
pymavlink's codec on both sides: the velocity-aware force keeps the vehicles d_saf apart
(and clear of a moving obstacle) and each gets back to its reference; without it they
collide, and the exit status says so."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import yaml
from conftest import config, vfmav

from vfmav import fleet, mission
from vfmav.guidance import build
from vfmav.mavlink.link import endpoint
from vfmav.service import GuidanceService, Options
from vfmav.service.shell import RUNNING, GcsText

FLEETS = ["fleet_crossing", "fleet_head_on", "fleet_obstacle"]


@pytest.mark.parametrize("name", FLEETS)
def test_the_force_keeps_every_vehicle_clear_and_back_on_its_reference(
    name: str, tmp_path: Path
) -> None:
    r = vfmav("fleet-demo", str(config(name)), "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    f = fleet.load(config(name))
    d_saf = f.vehicles[0].mission.avoidance.d_saf_m
    assert s["collisions"] == 0
    if len(f.vehicles) > 1:
        assert s["min_separation_m"] >= d_saf
    for vname, m in s["vehicles"].items():
        assert m["conflict_end_s"] is not None, vname  # it met traffic, and got past it
        assert m["back_after_s"] is not None and m["back_after_s"] <= 10.0, (vname, m)
        assert m["on_track"] and m["blocked_at_s"] is None and m["not_following"] == []
        if m["min_obstacle_clearance_m"] is not None:  # the moving obstacle, where it was
            assert m["min_obstacle_clearance_m"] >= d_saf
        assert (tmp_path / vname / f"{vname}_vf.csv").exists()
    assert "TRAFFIC: avoiding" in r.stderr
    assert " 0 lockstep timeouts" in r.stderr  # every pose frame answered, the first too
    for v in f.vehicles:  # every line of a service names its vehicle
        assert f"[{v.name}] phase ready" in r.stderr


@pytest.mark.parametrize("name", FLEETS)
def test_without_the_force_they_collide_and_the_exit_status_says_so(name: str) -> None:
    r = vfmav(
        "fleet-demo", str(config(name)), "--set", "avoidance.vehicles.enabled=false", "--json"
    )
    s = json.loads(r.stdout)
    assert s["collisions"] >= 1
    assert r.returncode in (4, 5)  # 5: the static brake stopped the rover before the obstacle
    assert "COLLISION" in r.stderr and "Traceback" not in r.stderr


def test_a_bad_fleet_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    path = tmp_path / "f.yaml"
    path.write_text("vehicles:\n  - {name: a, sysid: 0, mission: {}}\n")
    r = vfmav("fleet-demo", str(path))
    assert r.returncode == 2 and "vehicles[0].sysid" in r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    r = vfmav("demo", str(config("fleet_head_on")))
    assert r.returncode == 2 and "a fleet file, not a mission" in r.stderr


def test_services_in_one_process_send_only_their_own_lines_to_their_vehicle() -> None:
    f = fleet.load(config("fleet_head_on"))
    services = [
        GuidanceService(build(v.mission), endpoint("tcp:127.0.0.1:9"), Options(label=v.name))
        for v in f.vehicles
    ]
    sent: dict[str, list[str]] = {v.name: [] for v in f.vehicles}
    handlers = []
    for v, svc in zip(f.vehicles, services, strict=True):
        svc.statustext = lambda level, text, name=v.name: sent[name].append(text)  # type: ignore[method-assign]
        handlers.append(GcsText(svc))
    logger = logging.getLogger("vfmav.test")
    for h in handlers:
        logger.addHandler(h)
    try:
        for svc in services:
            token = RUNNING.set(svc)
            logger.warning("from %s", svc.opt.label)
            RUNNING.reset(token)
    finally:
        for h in handlers:
            logger.removeHandler(h)
    assert sent == {v.name: [f"from {v.name}"] for v in f.vehicles}


@pytest.mark.parametrize(
    ("change", "named"),
    [
        # the fleet's shared obstacles are named where they are written, not in each mission
        ("d['obstacles'] = [{'circle': {'centre_m': [1, 2], 'radius_m': 2, 'velocity_m_s': [1]}}]",
         "obstacles[0].circle.velocity_m_s"),
        # so is a default no vehicle's mission overrides
        ("d['defaults']['guidance']['c'] = -1", "defaults.guidance.c"),
        # and a vehicle's own value is its mission's
        ("d['vehicles'][1]['mission']['guidance'] = {'k': -1}", "vehicles[1].mission.guidance.k"),
        ("d['vehicles'][0]['mission']['obstacles'] = "
         "[{'circle': {'centre_m': [5, 5], 'radius_m': -2}}]",
         "vehicles[0].mission.obstacles[0].circle"),
    ],
)  # fmt: skip
def test_a_bad_field_is_named_where_the_fleet_file_gives_it(
    tmp_path: Path, change: str, named: str
) -> None:
    d = yaml.safe_load(config("fleet_head_on").read_text())
    exec(change)
    path = tmp_path / "f.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(mission.MissionError) as e:
        fleet.load(path)
    assert e.value.where.startswith(named), str(e.value)
