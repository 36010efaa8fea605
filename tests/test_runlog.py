"""The run log: a bounded ring keeps the newest rows, the streamed CSV keeps every row."""

from __future__ import annotations

import csv
import functools
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import config

from vfmav import guidance, mission, sim
from vfmav.runlog import COLUMNS, RunLog

WIDTH = len(COLUMNS)
DT = 0.02  # 50 Hz rows


def row(i: int) -> tuple[float, ...]:
    """Row ``i``: t = i * DT, every other column a value unique to (row, column)."""
    return (i * DT, *(i + j / 100.0 for j in range(1, WIDTH)))


def expected(first: int, stop: int) -> np.ndarray:
    return np.array([row(i) for i in range(first, stop)])


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open(newline="", encoding="utf-8") as fh:
        header, *cells = list(csv.reader(fh))
    values = [[math.inf if c == "" else float(c) for c in r] for r in cells]
    return header, np.array(values).reshape(-1, WIDTH)


def test_bounded_log_holds_the_newest_rows_in_order_after_wrapping() -> None:
    keep, n = 3000, 7777  # grown 1024 -> 2048 -> 3000 rows, then wrapped twice and more
    log = RunLog(keep=keep)
    for i in range(n):
        log._add(row(i))
    assert log.total == n
    assert len(log.rows) == keep
    assert not log.complete
    np.testing.assert_array_equal(log.array(), expected(n - keep, n))
    assert log.rows[0] == row(n - keep)
    assert log.rows[-1] == row(n - 1)
    assert log.rows[-2][-3] == row(n - 2)[-3]
    assert list(log.rows) == [row(i) for i in range(n - keep, n)]
    assert log.rows[10:13] == [row(n - keep + 10 + k) for k in range(3)]
    np.testing.assert_array_equal(
        log.column("cross_track_m"), expected(n - keep, n)[:, COLUMNS.index("cross_track_m")]
    )
    assert log.kept_s() == pytest.approx((keep - 1) * DT)
    assert log.run_s() == pytest.approx((n - 1) * DT)
    with pytest.raises(IndexError):
        log.rows[keep]
    with pytest.raises(IndexError):
        log.rows[-keep - 1]


@pytest.mark.parametrize("keep", [1, 700, 1024, 5000])
def test_ring_memory_stops_at_keep_rows(keep: int) -> None:
    log = RunLog(keep=keep)
    limit = keep * WIDTH * 8
    sizes = set()
    for i in range(3 * keep + 10):
        log._add(row(i))
        assert log.nbytes <= limit
        sizes.add(log.nbytes)
    assert log.nbytes == limit
    assert len(sizes) <= 4  # grown in chunks, not row by row
    np.testing.assert_array_equal(log.array(), expected(2 * keep + 10, 3 * keep + 10))


def test_unbounded_log_keeps_every_row() -> None:
    n = 5000
    log = RunLog()
    for i in range(n):
        log._add(row(i))
    assert log.complete
    assert log.total == len(log.rows) == n
    np.testing.assert_array_equal(log.array(), expected(0, n))
    assert log.kept_s() == log.run_s() == pytest.approx((n - 1) * DT)
    assert log.nbytes == 8192 * WIDTH * 8  # doubled from 1024 rows


def test_empty_log() -> None:
    log = RunLog(keep=10)
    assert not log.rows
    assert len(log.rows) == 0
    assert list(log.rows) == []
    assert log.array().shape == (0, WIDTH)
    assert log.kept_s() == 0.0
    with pytest.raises(IndexError):
        log.rows[-1]
    with pytest.raises(ValueError):
        RunLog(keep=0)


def test_streamed_csv_has_every_row_and_matches_the_kept_ones(tmp_path: Path) -> None:
    keep, n = 500, 4321
    path = tmp_path / "run.csv"
    log = RunLog(keep=keep, stream_to=path)
    for i in range(n):
        r = row(i)
        log._add((*r[:-1], math.inf) if i % 7 == 0 else r)  # inf written as an empty cell
    log.close()
    header, a = read_csv(path)
    assert header == list(COLUMNS)
    want = expected(0, n)
    want[::7, -1] = math.inf
    assert a.shape == (n, WIDTH)
    np.testing.assert_allclose(a, want, rtol=1e-5)  # 6 significant digits
    np.testing.assert_allclose(a[-keep:], log.array(), rtol=1e-5)
    assert np.all(np.diff(a[:, 0]) > 0)


def test_stream_is_flushed_as_rows_come_not_only_at_close(tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    log = RunLog(keep=100, stream_to=path)
    for i in range(round(5.0 / DT) + 1):  # 5 s of rows
        log._add(row(i))
    _, on_disk = read_csv(path)  # still open
    assert on_disk[-1, 0] >= 5.0 - 1.0 - 1e-9  # at most about a second behind
    log.close()
    _, closed = read_csv(path)
    assert len(closed) == log.total


def test_write_csv_to_the_streamed_path_only_closes_it(tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    log = RunLog(keep=50, stream_to=path)
    for i in range(200):
        log._add(row(i))
    log.write_csv(path)
    _, a = read_csv(path)
    assert len(a) == 200  # every row, not the 50 held
    other = tmp_path / "held.csv"
    log.write_csv(other)
    _, held = read_csv(other)
    np.testing.assert_allclose(held, expected(150, 200), rtol=1e-5)


@functools.cache
def _paper_obstacle() -> guidance.Scenario:
    return guidance.build(mission.load(config("paper_obstacle")))


def test_bounded_streamed_log_of_a_real_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scenario = _paper_obstacle()
    full = sim.run(scenario).log
    keep, path = 1500, tmp_path / "stream.csv"
    bounded = RunLog(keep=keep, stream_to=path)
    monkeypatch.setattr(sim, "RunLog", lambda: bounded)
    sim.run(scenario)
    bounded.close()
    assert full.complete and bounded.total == full.total > keep
    np.testing.assert_array_equal(bounded.array(), full.array()[-keep:])
    assert bounded.rows[-1] == full.rows[-1]
    assert isinstance(bounded.rows[-1][-2], float)
    whole = tmp_path / "full.csv"
    full.write_csv(whole)
    assert path.read_bytes() == whole.read_bytes()


def test_the_service_keeps_a_bounded_log_and_streams_every_step_under_out(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """`vfmav run`'s service over a real socket to the SITL: the rows held stop at the bound,
    the CSV under --out has every step as the run goes, and the metrics say what they cover."""
    import asyncio

    from vfmav.demo import InProcessSitl, sitl_command
    from vfmav.mavlink.link import endpoint
    from vfmav.service import GuidanceService, Options

    path = str(config("paper_line"))
    keep = 400

    async def run() -> GuidanceService:
        sitl, conn = await InProcessSitl.start(sitl_command(path, [], True, 1.0, []))
        svc = GuidanceService(
            guidance.build(mission.load(path)),
            endpoint(conn),
            Options(autopilot="ardupilot", arm=True, set_mode=True, out=tmp_path, keep_rows=keep),
        )
        try:
            await svc.run()
        finally:
            await sitl.stop()
        return svc

    with caplog.at_level("WARNING"):
        svc = asyncio.run(run())
        m = svc.metrics()
    steps = svc.core.counters.steps
    assert steps > 3 * keep  # the run outgrew the bound
    assert len(svc.log.rows) == keep and svc.log.total == steps
    assert svc.log.nbytes <= keep * len(COLUMNS) * 8
    with (tmp_path / "paper_line_vf.csv").open() as fh:
        rows = list(csv.reader(fh))[1:]
    assert len(rows) == steps  # every step on disk
    assert float(rows[-1][0]) == pytest.approx(svc.log.rows[-1][0], abs=1e-5)
    assert any("metrics over the last" in r.getMessage() for r in caplog.records)
    assert m["duration_s"] == pytest.approx(svc.log.kept_s(), abs=1e-9)


def test_the_status_line_reads_the_errors_of_the_last_row() -> None:
    from vfmav.law import VehicleState
    from vfmav.mavlink.link import endpoint
    from vfmav.service import GuidanceService, Options

    # GIVEN a service whose last run-log row is of a vehicle 2 m beside its line, with an
    # obstacle 7.5 m away (the columns after the errors: clearance, then other vehicles' force)
    sc = guidance.build(mission.load(config("paper_line")))
    svc = GuidanceService(sc, endpoint("tcp:127.0.0.1:9"), Options())
    g = guidance.Guidance(sc)
    ref = sc.path.cursor().closest(sc.start.x_m, sc.start.y_m).reference()
    h = ref.heading_rad
    state = VehicleState(ref.x_m - 2.0 * math.sin(h), ref.y_m + 2.0 * math.cos(h), h, 20.0)
    step = g.step(0.0, state)
    svc.log.append(0.0, state, step, 7.5)
    row = svc.log.rows[-1]
    tracking = row[COLUMNS.index("tracking_error_m")]
    assert abs(row[COLUMNS.index("cross_track_m")]) == pytest.approx(2.0, abs=1e-6)
    # THEN the status line says those errors, not the columns beside them
    line = svc.status_line()
    assert f"tracking {tracking:.2f} m, cross-track 2.00 m" in line, line
