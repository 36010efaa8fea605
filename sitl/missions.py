"""The SITL's mission store: the MAVLink mission protocol as ArduPilot answers it.

Three lists, by mission_type (MISSION, FENCE, RALLY), each of MISSION_ITEM_INT as uploaded.
Upload: MISSION_COUNT, then the store asks for each item in turn (MISSION_REQUEST_INT, asked
again when a wrong one comes or none within :data:`REQUEST_RETRY_S`), MISSION_ACK ACCEPTED
after the last; a count of 0, or MISSION_CLEAR_ALL, clears the list. Download:
MISSION_REQUEST_LIST gets MISSION_COUNT, each MISSION_REQUEST_INT (or the old
MISSION_REQUEST) its MISSION_ITEM_INT, a request past the end MISSION_ACK INVALID_SEQUENCE.
ArduPilot's item 0 of a mission is home; the store keeps what it is sent, as it is sent.
Sans-I/O: messages in, (message, peer) out through ``send``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vfmav.mavlink import codec as mc

log = logging.getLogger(__name__)
mav = mc.mav
REQUEST_RETRY_S = 0.5
"""An upload whose next item has not come within this long is asked for again..."""
UPLOAD_GIVE_UP_S = 5.0
"""...and given up after this long without one (MISSION_ACK OPERATION_CANCELLED)."""
MAX_ITEMS = 700


@dataclass
class Upload:
    peer: Any
    source: tuple[int, int]
    mission_type: int
    count: int
    items: list[Any] = field(default_factory=list)
    asked_at: float = 0.0
    last_item_at: float = 0.0


class MissionStore:
    """``send(msg, peer)`` sends; ``now()`` is the SITL's clock (s)."""

    def __init__(self, codec: mc.Codec, send: Callable[[Any, Any], None], now: Callable[[], float]):
        self.m = codec.mav
        self.send = send
        self.now = now
        self.lists: dict[int, list[Any]] = {
            mav.MAV_MISSION_TYPE_MISSION: [],
            mav.MAV_MISSION_TYPE_FENCE: [],
            mav.MAV_MISSION_TYPE_RALLY: [],
        }
        self.upload: Upload | None = None

    # -- upload -----------------------------------------------------------------------------
    def on_count(self, msg: Any, peer: Any) -> None:
        kind = int(getattr(msg, "mission_type", 0))
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind not in self.lists:
            self._ack(src, peer, kind, mav.MAV_MISSION_UNSUPPORTED)
            return
        if msg.count > MAX_ITEMS:
            self._ack(src, peer, kind, mav.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self.lists[kind] = []
            self._ack(src, peer, kind, mav.MAV_MISSION_ACCEPTED)
            return
        now = self.now()
        self.upload = Upload(peer, src, kind, int(msg.count), [], now, now)
        self._request(self.upload)

    def on_item(self, msg: Any, peer: Any) -> None:
        up = self.upload
        kind = int(getattr(msg, "mission_type", 0))
        if up is None or kind != up.mission_type:
            return
        if msg.seq != len(up.items):  # not the one asked for: ask again
            self._request(up)
            return
        up.items.append(msg)
        up.last_item_at = self.now()
        if len(up.items) < up.count:
            self._request(up)
            return
        self.lists[kind] = up.items
        self.upload = None
        self._ack(up.source, peer, kind, mav.MAV_MISSION_ACCEPTED)
        log.info("stored %d items of mission type %d", len(up.items), kind)

    def on_clear_all(self, msg: Any, peer: Any) -> None:
        kind = int(getattr(msg, "mission_type", 0))
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == mav.MAV_MISSION_TYPE_ALL:
            for k in self.lists:
                self.lists[k] = []
        elif kind in self.lists:
            self.lists[kind] = []
        else:
            self._ack(src, peer, kind, mav.MAV_MISSION_UNSUPPORTED)
            return
        self._ack(src, peer, kind, mav.MAV_MISSION_ACCEPTED)

    def tick(self) -> None:
        """Ask again for an item that has not come; give an upload up that has stalled."""
        up = self.upload
        if up is None:
            return
        now = self.now()
        if now - up.last_item_at > UPLOAD_GIVE_UP_S:
            self.upload = None
            self._ack(up.source, up.peer, up.mission_type, mav.MAV_MISSION_OPERATION_CANCELLED)
        elif now - up.asked_at > REQUEST_RETRY_S:
            self._request(up)

    def _request(self, up: Upload) -> None:
        up.asked_at = self.now()
        self.send(
            self.m.mission_request_int_encode(*up.source, len(up.items), up.mission_type), up.peer
        )

    # -- download ---------------------------------------------------------------------------
    def on_request_list(self, msg: Any, peer: Any) -> None:
        kind = int(getattr(msg, "mission_type", 0))
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind not in self.lists:
            self._ack(src, peer, kind, mav.MAV_MISSION_UNSUPPORTED)
            return
        self.send(self.m.mission_count_encode(*src, len(self.lists[kind]), kind), peer)

    def on_request(self, msg: Any, peer: Any) -> None:
        kind = int(getattr(msg, "mission_type", 0))
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        items = self.lists.get(kind)
        if items is None:
            self._ack(src, peer, kind, mav.MAV_MISSION_UNSUPPORTED)
            return
        if not 0 <= msg.seq < len(items):
            self._ack(src, peer, kind, mav.MAV_MISSION_INVALID_SEQUENCE)
            return
        i = items[msg.seq]
        self.send(
            self.m.mission_item_int_encode(
                *src, i.seq, i.frame, i.command, 0, i.autocontinue,
                i.param1, i.param2, i.param3, i.param4, i.x, i.y, i.z, kind,
            ),
            peer,
        )  # fmt: skip

    def _ack(self, target: tuple[int, int], peer: Any, kind: int, result: int) -> None:
        self.send(self.m.mission_ack_encode(*target, result, kind), peer)
