"""Bad options and damaged files, table-driven: each is one line on stderr naming the option or
the file (and its field or column), exit status 2, no traceback. ``vfmav-sitl``'s options,
serial addresses, world files, ``vfmav tune``'s files and ``--plot``, and the run files
``vfmav report`` reads."""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import pytest
from sitl_harness import CLI, ROOT

EXIT_USAGE = 2
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (DEBUG|INFO|WARNING) ")
"""A log line (the SITL's autopilot says it is ready before its ports open)."""
SITL = (sys.executable, "-m", "sitl")
MISSION = (
    "reference: {segments: [{duration_s: 4, speed_m_s: 2}]}\nsim: {duration_s: 4, rate_hz: 20}\n"
)
"""A tiny mission: 4 s at 20 Hz (tune flies it in well under a second)."""
FLEET = """\
name: two
duration_s: 2
vehicles:
  - {name: a, sysid: 1, mission: {reference: {segments: [{duration_s: 1}]}}}
  - {name: b, sysid: 2, mission: {reference: {segments: [{duration_s: 1}]},
     vehicle: {start: {x_m: 50, y_m: 0, heading_rad: 0}}}}
"""
QUICK = ("--endpoint", "tcpin:127.0.0.1:0")
"""An ephemeral port, so that a SITL that (wrongly) starts clashes with nothing."""
END = ("--duration", "1")
"""... and ends soon (where the option under test is not --duration)."""


def run(
    cmd: tuple[str, ...], *args: str, timeout_s: float = 60.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*cmd, *args], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT
    )


def assert_one_line(r: subprocess.CompletedProcess[str], prog: str, says: str) -> None:
    """Exit 2, no traceback, and one error line (besides log lines) that says ``says``."""
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.returncode == EXIT_USAGE, r.stderr[-3000:]
    errors = [line for line in r.stderr.strip().splitlines() if not LOG_LINE.match(line)]
    assert len(errors) == 1 and errors[0].startswith(f"{prog}: error: "), r.stderr
    assert says in errors[0], errors[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("bad_options")
    texts: dict[str, str | bytes] = {
        "mission": MISSION,
        "bin": b"\xff\xfe",
        "ap": "reference: {source: autopilot}\nsim: {duration_s: 4}\n",
        "world": "name: w\n",
        "fleet": FLEET,
    }
    out = {"tmp": str(tmp)}
    for name, text in texts.items():
        p = tmp / f"{name}.yaml"
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
        out[name] = str(p)
    return out


class Bad(NamedTuple):
    """A command line (``{name}``: one of the files) and what its error line must say."""

    id: str
    args: tuple[str, ...]
    says: str
    sitl: bool = True


BAD = [
    # -- vfmav-sitl -----------------------------------------------------------------------------
    Bad("home_nan", ("--home", "1,2,3,nan", *QUICK, *END), "--home '1,2,3,nan': expected"),
    Bad("home_inf", ("--home", "0,0,inf", *QUICK, *END), "--home '0,0,inf': expected"),
    Bad(
        "endpoint_no_device",
        ("--endpoint", "/dev/nonexist,57600", *END),
        "--endpoint /dev/nonexist",
    ),
    Bad("endpoint_baud", ("--endpoint", "/dev/pts/0,-5", *END), "'/dev/pts/0,-5': baud rate -5"),
    Bad("endpoint_baud_0", ("--endpoint", "/dev/pts/0,0", *END), "baud rate 0"),
    Bad(
        "lockstep_timeout_negative",
        ("--lockstep", "--lockstep-timeout", "-1", *QUICK, *END),
        "--lockstep-timeout -1",
    ),
    Bad(
        "lockstep_timeout_nan",
        ("--lockstep-timeout", "nan", *QUICK, *END),
        "--lockstep-timeout nan",
    ),
    Bad("duration_negative", ("--duration", "-5", *QUICK), "--duration -5"),
    Bad("duration_nan", ("--duration", "nan", *QUICK), "--duration nan"),
    Bad("duration_zero", ("--duration", "0", *QUICK), "--duration 0"),
    Bad("speedup_nan", ("--speedup", "nan", *QUICK, *END), "--speedup nan"),
    Bad("speedup_inf", ("--speedup", "inf", *QUICK, *END), "--speedup inf"),
    Bad("fleet_speedup_nan", ("--fleet", "{fleet}", "--speedup", "nan", *END), "--speedup nan"),
    Bad(
        "fleet_lockstep_timeout",
        ("--fleet", "{fleet}", "--lockstep-timeout", "nan", *END),
        "--lockstep-timeout nan",
    ),
    Bad(
        "set_without_mission",
        ("--set", "sitl.bogus=1", *QUICK, *END),
        "--set sitl.bogus=1: --set needs",
    ),
    Bad(
        "set_with_world",
        ("--world", "{world}", "--set", "sitl.seed=3", *QUICK, *END),
        "--set needs --mission",
    ),
    Bad("seed_negative", ("--seed", "-1", *QUICK, *END), "--seed -1"),
    Bad("world_not_utf8", ("--world", "{bin}", *QUICK, *END), "{bin}: not UTF-8"),
    # -- vfmav ----------------------------------------------------------------------------------
    Bad(
        "run_baud",
        ("run", "{mission}", "--connect", "/dev/pts/0,-5"),
        "--connect '/dev/pts/0,-5': baud rate",
        False,
    ),
    Bad(
        "tune_vehicle_not_utf8",
        ("tune", "{mission}", "--vehicle", "{bin}", "--no-plot"),
        "{bin}: not UTF-8",
        False,
    ),
    Bad(
        "tune_autopilot_mission",
        ("tune", "{ap}", "--no-plot"),
        "{ap}: reference.source: autopilot: vfmav tune has no",
        False,
    ),
    Bad(
        "tune_plot_folder",
        ("tune", "{mission}", "--plot", "{tmp}"),
        "--plot {tmp}: a folder",
        False,
    ),
    Bad(
        "tune_plot_format",
        ("tune", "{mission}", "--plot", "{tmp}/map.d"),
        "'.d' is not an image format",
        False,
    ),
]


@pytest.mark.parametrize("case", BAD, ids=[b.id for b in BAD])
def test_a_bad_option_is_one_line_and_exit_2(files: dict[str, str], case: Bad) -> None:
    args = tuple(a.format(**files) for a in case.args)
    r = run(SITL if case.sitl else CLI, *args)
    assert_one_line(r, "vfmav-sitl" if case.sitl else "vfmav", case.says.format(**files))
    assert r.stdout == ""


def test_tune_names_the_plot_it_wrote(files: dict[str, str]) -> None:
    tmp = Path(files["tmp"])
    r = run(CLI, "tune", files["mission"], "--k", "1", "--zeta", "1", "--plot", str(tmp / "map"))
    assert r.returncode == 0, r.stderr
    assert f"plot:       {tmp / 'map.png'}\n" in r.stdout  # the file matplotlib wrote
    assert (tmp / "map.png").stat().st_size > 1000


# -- vfmav report: a real run's files, one of them damaged ---------------------------------------
STEM = "rover_obstacle_vf"


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short ``vfmav sim --out`` run (with a sensed-points file beside it), reportable."""
    out = tmp_path_factory.mktemp("report_run")
    mission = ROOT / "configs" / "rover_obstacle.yaml"
    r = run(CLI, "sim", str(mission), "--out", str(out), "--set", "sim.duration_s=2")
    assert r.returncode == 0, r.stderr
    (out / f"{STEM}_sensed.csv").write_text("t_s,x_m,y_m\r\n0.5,10,1\r\n")
    for name in (f"{STEM}.csv", f"{STEM}_scene.json", f"{STEM}.json"):
        assert (out / name).is_file()
    return out


def drop_column(name: str) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        i = rows[0].index(name)
        with path.open("w", newline="") as fh:
            csv.writer(fh).writerows([r[:i] + r[i + 1 :] for r in rows])

    return damage


def edit_json(**change: object) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        data = json.loads(path.read_text())
        path.write_text(json.dumps({**data, **change}))

    return damage


def truncate(path: Path) -> None:
    text = path.read_text()
    path.write_text(text[: len(text) // 2])


def text(body: str | bytes) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        if isinstance(body, bytes):
            path.write_bytes(body)
        else:
            path.write_text(body)

    return damage


def append_row(path: Path) -> None:
    with path.open("a") as fh:
        fh.write("1,2\r\n")


RUN, SCENE, METRICS, SENSED = (
    f"{STEM}.csv",
    f"{STEM}_scene.json",
    f"{STEM}.json",
    f"{STEM}_sensed.csv",
)
DAMAGED = [
    ("metrics_truncated", METRICS, truncate, "not JSON"),
    ("metrics_list", METRICS, text("[1, 2]"), "expected a JSON object, got list"),
    ("metrics_not_utf8", METRICS, text(b"\xff\xfe"), "not UTF-8"),
    (
        "metrics_text_number",
        METRICS,
        edit_json(final_tracking_error_m="far"),
        "final_tracking_error_m: expected a number",
    ),
    ("scene_list", SCENE, text("[]"), "expected a JSON object, got list"),
    ("scene_path_text", SCENE, edit_json(path_m="x"), "path_m: expected a list of [x, y] points"),
    ("scene_path_flat", SCENE, edit_json(path_m=[1, 2, 3]), "path_m"),
    ("scene_obstacle", SCENE, edit_json(obstacles=[{"circle": {"radius_m": 1}}]), "obstacles.0"),
    ("scene_obstacles_text", SCENE, edit_json(obstacles="none"), "obstacles: expected a list"),
    ("scene_mission_number", SCENE, edit_json(mission=3), "mission: expected a string"),
    ("csv_no_y", RUN, drop_column("y_m"), "no column y_m"),
    ("csv_not_utf8", RUN, text(b"t_s,x_m\r\n\xff\xfe\r\n"), "not UTF-8"),
    ("csv_short_row", RUN, append_row, "cells, its header has"),
    ("sensed_no_x", SENSED, drop_column("x_m"), "no column x_m"),
    ("sensed_not_utf8", SENSED, text(b"\xff"), "not UTF-8"),
]


def test_the_undamaged_run_reports(run_folder: Path, tmp_path: Path) -> None:
    folder = shutil.copytree(run_folder, tmp_path / "run")
    r = run(CLI, "report", str(folder))
    assert r.returncode == 0, r.stderr
    assert (folder / "report.html").is_file()


@pytest.mark.parametrize(
    ("file", "damage", "says"), [d[1:] for d in DAMAGED], ids=[d[0] for d in DAMAGED]
)
def test_a_damaged_run_file_is_one_line_naming_it(
    run_folder: Path, tmp_path: Path, file: str, damage: Callable[[Path], None], says: str
) -> None:
    folder = shutil.copytree(run_folder, tmp_path / "run")
    damage(folder / file)
    r = run(CLI, "report", str(folder))
    assert_one_line(r, "vfmav", f"{folder / file}: ")
    assert says in r.stderr
    assert not (folder / "report.html").exists()
