"""Downloading the autopilot's mission, fence or rally points: the MAVLink mission protocol.

MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (seq) -> MISSION_ITEM_INT, for
each item in turn; MISSION_ACK ACCEPTED at the end. A request that gets no answer within
``timeout_s`` is sent again, up to ``tries`` times; then the download fails with one line
saying what did not come. The shell feeds the answers in (:meth:`MissionClient.on_message`).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import Any

from vfmav.mavlink import codec as mc

mav = mc.mav
TYPE_NAMES = {
    mav.MAV_MISSION_TYPE_MISSION: "mission",
    mav.MAV_MISSION_TYPE_FENCE: "fence",
    mav.MAV_MISSION_TYPE_RALLY: "rally points",
}


class MissionError(Exception):
    """A download that could not be finished: one line."""


class MissionClient:
    def __init__(self, send: Callable[[Any], None], codec: mc.Codec) -> None:
        self.send = send
        self.codec = codec
        self._count: dict[int, int] = {}
        self._items: dict[tuple[int, int], Any] = {}
        self._refused: dict[int, int] = {}
        self._arrived = asyncio.Event()

    def on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        mission_type = int(getattr(msg, "mission_type", 0))
        if kind == "MISSION_COUNT":
            self._count[mission_type] = int(msg.count)
        elif kind == "MISSION_ITEM_INT":
            self._items[(mission_type, int(msg.seq))] = msg
        elif kind == "MISSION_ACK" and msg.type != mav.MAV_MISSION_ACCEPTED:
            self._refused[mission_type] = int(msg.type)
        else:
            return
        self._arrived.set()

    async def _wait(self, done: Callable[[], bool], ask: Callable[[], None], timeout_s: float,
                    tries: int) -> bool:  # fmt: skip
        for _ in range(tries):
            if done():
                return True
            self._arrived.clear()
            ask()
            end = asyncio.get_running_loop().time() + timeout_s
            while not done():
                left = end - asyncio.get_running_loop().time()
                if left <= 0:
                    break
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._arrived.wait(), left)
                self._arrived.clear()
            if done():
                return True
        return done()

    async def download(
        self, target: tuple[int, int], mission_type: int, timeout_s: float = 1.0, tries: int = 5
    ) -> list[Any]:
        """The autopilot's list of ``mission_type`` (MISSION_ITEM_INT messages, in order)."""
        name = TYPE_NAMES.get(mission_type, f"mission type {mission_type}")
        m = self.codec.mav
        self._count.pop(mission_type, None)
        self._refused.pop(mission_type, None)

        def refused() -> None:
            if mission_type in self._refused:
                raise MissionError(
                    f"MISSION DOWNLOAD: the autopilot refused the {name} "
                    f"(MISSION_ACK {self._refused[mission_type]})"
                )

        def counted() -> bool:
            refused()
            return mission_type in self._count

        ok = await self._wait(
            counted,
            lambda: self.send(m.mission_request_list_encode(*target, mission_type)),
            timeout_s,
            tries,
        )
        if not ok:
            raise MissionError(
                f"MISSION DOWNLOAD: no MISSION_COUNT for the {name} after {tries} requests"
            )
        items = []
        for seq in range(self._count[mission_type]):
            key = (mission_type, seq)
            self._items.pop(key, None)

            def came(key: tuple[int, int] = key) -> bool:
                refused()
                return key in self._items

            def ask(seq: int = seq) -> None:
                self.send(m.mission_request_int_encode(*target, seq, mission_type))

            got = await self._wait(came, ask, timeout_s, tries)
            if not got:
                raise MissionError(
                    f"MISSION DOWNLOAD: item {seq} of the {name} never came ({tries} requests)"
                )
            items.append(self._items.pop(key))
        self.send(m.mission_ack_encode(*target, mav.MAV_MISSION_ACCEPTED, mission_type))
        return items
