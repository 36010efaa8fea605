"""Mission files and `vfmav sim`: the schema, its errors, the CLI contract."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import CONFIGS, config, vfmav

from vfmav import fleet, mission

PAPER = ["paper_line", "paper_circle", "paper_curve", "paper_path_following", "paper_obstacle"]


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_mission_loads(path: Path) -> None:
    if path.stem.startswith("fleet_"):  # a fleet file: each vehicle's mission loads
        f = fleet.load(path)
        assert f.name == path.stem and len(f.vehicles) >= 1
        with pytest.raises(mission.MissionError, match="a fleet file, not a mission"):
            mission.load(path)
        return
    m = mission.load(path)
    assert m.name == path.stem


@pytest.mark.parametrize("name", PAPER)
def test_paper_missions_are_the_paper_vehicle_at_50_hz(name: str) -> None:
    m = mission.load(config(name))
    assert m.sim.rate_hz == 50
    assert m.vehicle.limits.speed_max_m_s == math.inf
    assert m.vehicle.limits.yaw_rate_max_rad_s == math.inf
    assert m.vehicle.lags.speed_tau_s == 0 and m.vehicle.lags.yaw_rate_tau_s == 0
    assert m.reference.start.heading_rad == pytest.approx(math.pi / 2)
    assert m.guidance.k == pytest.approx(0.1) and m.guidance.c == pytest.approx(2 * 0.1**0.5)


def test_yaml_maps_onto_frozen_dataclasses() -> None:
    m = mission.load(config("paper_obstacle"))
    with pytest.raises(AttributeError):
        m.guidance.k = 1.0  # type: ignore[misc]
    assert m.obstacles[0].circle is not None
    assert m.obstacles[0].circle.centre_m == (400.0, 250.0)
    assert m.avoidance.k_o == 10 and m.avoidance.scanner.range_m == 200


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    return p


GOOD = """
reference:
  segments: [{duration_s: 10, speed_m_s: 5, yaw_rate_rad_s: 0}]
sim: {duration_s: 10}
"""


@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("guidance: {k: -1}", "guidance.k", "> 0"),
        ("guidance: {k: abc}", "guidance.k", "unknown name"),
        ("guidance: {kk: 1}", "guidance.kk", "unknown key"),
        ("guidance: {centripetal: 3}", "guidance.centripetal", "true or false"),
        ("guidance: {law: foo}", "guidance.law", "one of"),
        ("guidance: {c: .nan}", "guidance.c", "NaN"),
        ("sim: {duration_s: 0}", "sim.duration_s", "> 0"),
        (
            "reference: {segments: [{duration_s: 1, yaw_rate_rad_s: \"__import__('os')\"}]}",
            "reference.segments[0].yaw_rate_rad_s",
            "may be called",
        ),
        ("reference: {segments: []}", "reference.segments", "at least one"),
        ("reference: {mode: trajectory, shape: circle}", "reference.shape", "curve"),
        ("obstacles: [{circle: {radius_m: -1}}]", "obstacles[0].circle.radius_m", "> 0"),
        (
            "vehicle: {limits: {speed_max_m_s: .inf, speed_min_m_s: .inf}}",
            "vehicle.limits.speed_min_m_s",
            "finite",
        ),
        ("[1, 2]", "", "mapping"),
    ],
)
def test_bad_fields_name_the_file_and_the_dotted_field(
    tmp_path: Path, text: str, where: str, what: str
) -> None:
    p = write(tmp_path, text)
    with pytest.raises(mission.MissionError) as info:
        mission.load(p)
    msg = str(info.value)
    assert msg.startswith(str(p))
    assert where in msg and what in msg
    assert "\n" not in msg


def test_set_overrides_are_yaml_scalars(tmp_path: Path) -> None:
    p = write(tmp_path, GOOD)
    m = mission.load(
        p,
        [
            "guidance.k=0.4",
            "guidance.centripetal=false",
            "guidance.law=nlgl",
            "reference.segments.0.speed_m_s=7",
        ],
    )
    assert m.guidance.k == 0.4 and m.guidance.centripetal is False and m.guidance.law == "nlgl"
    assert m.reference.segments[0].speed_m_s == 7


def test_sim_json_has_the_metrics(tmp_path: Path) -> None:
    r = vfmav("sim", str(config("paper_path_following")), "--json", "--set", "sim.duration_s=20")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in (
        "mission",
        "law",
        "duration_s",
        "max_cross_track_m",
        "rms_cross_track_m",
        "max_tracking_error_m",
        "final_tracking_error_m",
        "overshoot_m",
        "settling_time_s",
        "min_obstacle_clearance_m",
        "collisions",
        "saturated_fraction",
    ):
        assert key in out
    assert out["law"] == "vf" and out["duration_s"] == pytest.approx(20.0)


def test_sim_out_writes_csv_and_plot(tmp_path: Path) -> None:
    r = vfmav(
        "sim",
        str(config("paper_obstacle")),
        "--out",
        str(tmp_path / "o"),
        "--set",
        "sim.duration_s=5",
        "--law",
        "vf",
    )
    assert r.returncode == 0, r.stderr
    csv = (tmp_path / "o" / "paper_obstacle_vf.csv").read_text().splitlines()
    assert csv[0].startswith("t_s,x_m,y_m") and len(csv) == 5 * 50 + 2
    png = (tmp_path / "o" / "paper_obstacle_vf.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args",
    [
        ["sim", "no/such/file.yaml"],
        ["sim", "{bad"],
        ["sim", "CONFIG", "--set", "guidance.k=-2"],
        ["sim", "CONFIG", "--set", "nonsense"],
        ["sim", "CONFIG", "--set", "guidance.nope=1"],
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, args: list[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("guidance: {k: [1\n")
    args = [
        str(config("paper_line")) if a == "CONFIG" else (str(bad) if a == "{bad" else a)
        for a in args
    ]
    r = vfmav(*args, "--out", str(tmp_path / "never"))
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("vfmav: error:"), r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "never").exists()
