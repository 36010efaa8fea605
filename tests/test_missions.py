"""The mission protocol: the built-in SITL stores missions and fences as ArduPilot does
(MAVProxy's `wp load` and `fence load` against it), and the service's download reads them
back, item for item, over a real socket."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from sitl_harness import connect, mav, mavproxy, sitl

from vfmav.mavlink import codec as mc
from vfmav.mavlink.missions import MissionClient, MissionError

pytest.importorskip("MAVProxy")

WAYPOINTS = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t-35.363261\t149.165230\t584\t1
1\t0\t3\t178\t0\t4\t-1\t0\t0\t0\t0\t1
2\t0\t3\t16\t0\t0\t0\t0\t-35.362800\t149.165230\t10\t1
3\t0\t3\t16\t0\t0\t0\t0\t-35.362800\t149.166000\t10\t1
"""
FENCE = """QGC WPL 110
0\t0\t0\t5001\t4\t0\t0\t0\t-35.3640\t149.1640\t0\t1
1\t0\t0\t5001\t4\t0\t0\t0\t-35.3620\t149.1640\t0\t1
2\t0\t0\t5001\t4\t0\t0\t0\t-35.3620\t149.1670\t0\t1
3\t0\t0\t5001\t4\t0\t0\t0\t-35.3640\t149.1670\t0\t1
4\t0\t0\t5004\t5\t0\t0\t0\t-35.3630\t149.1660\t0\t1
"""


def rows(text: str) -> list[tuple[int, float, float, float]]:
    """(command, param1, lat, lon) of each row of a QGC WPL 110 file."""
    out = []
    for line in text.splitlines()[1:]:
        c = line.split("\t")
        out.append((int(c[3]), float(c[4]), float(c[8]), float(c[9])))
    return out


def download(conn: str, mission_type: int) -> list[Any]:
    """The service's own download, over its own pymavlink link to the SITL."""
    m = connect(conn)
    codec = mc.Codec(255, 190)
    client = MissionClient(lambda msg: m.mav.send(msg), codec)

    async def go() -> list[Any]:
        task = asyncio.create_task(client.download((1, 1), mission_type, 0.5, 5))
        while not task.done():
            msg = m.recv_match(type=["MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK"])
            if msg is not None:
                client.on_message(msg)
            await asyncio.sleep(0.002)
        return task.result()

    try:
        return asyncio.run(go())
    finally:
        m.close()


@pytest.mark.e2e
def test_mavproxy_loads_a_mission_and_a_fence_that_the_service_reads_back(tmp_path: Path) -> None:
    (tmp_path / "wp.txt").write_text(WAYPOINTS)
    (tmp_path / "fence.txt").write_text(FENCE)
    with sitl("--speedup", "1") as s:
        with mavproxy(s.tcp(), tmp_path) as mp:
            mp.expect(r"online system 1", timeout_s=30)
            at = mp.mark()
            mp.send(f"wp load {tmp_path / 'wp.txt'}")
            mp.expect(r"Sent all 4 waypoints", at, timeout_s=15)
            at = mp.mark()
            mp.send(f"fence load {tmp_path / 'fence.txt'}")
            mp.expect(r"Sent all 5 fence items", at, timeout_s=15)
        # THEN the service downloads both, item for item as MAVProxy sent them
        for mission_type, text in ((mav.MAV_MISSION_TYPE_MISSION, WAYPOINTS),
                                   (mav.MAV_MISSION_TYPE_FENCE, FENCE)):  # fmt: skip
            items = download(s.tcp(), mission_type)
            got = [(i.command, i.param1, i.x * 1e-7, i.y * 1e-7) for i in items]
            want = rows(text)
            assert [g[0] for g in got] == [w[0] for w in want]
            for g, w in zip(got, want, strict=True):
                assert g[1] == pytest.approx(w[1])
                if w[2] or w[3]:
                    assert g[2] == pytest.approx(w[2], abs=1e-7)
                    assert g[3] == pytest.approx(w[3], abs=1e-7)
        # AND rally points, never uploaded, are an empty list, not an error
        assert download(s.tcp(), mav.MAV_MISSION_TYPE_RALLY) == []


def test_a_download_from_nobody_fails_in_one_line() -> None:
    client = MissionClient(lambda msg: None, mc.Codec(255, 190))  # its requests go nowhere
    with pytest.raises(MissionError, match="no MISSION_COUNT for the mission after 2"):
        asyncio.run(client.download((1, 1), mav.MAV_MISSION_TYPE_MISSION, 0.1, 2))
