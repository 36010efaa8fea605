"""The least a companion does at 50 Hz: read the pose streams over TCP with pymavlink's
codec and answer each pose with a setpoint, nothing else (no law, no log, no checks).
`make bench` measures its CPU beside the service's, on the same SITL: what this machine
charges for the wake-ups, the parsing and the writes alone.

Usage: floor_client.py tcp:HOST:PORT [RATE_HZ]
"""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vfmav.mavlink import codec as mc


async def main(conn: str, rate_hz: float) -> None:
    host, port = conn.split(":")[1:]
    codec = mc.Codec(255, mc.MAV_COMP_ID_ONBOARD_COMPUTER)
    mav = mc.mav
    loop = asyncio.get_running_loop()

    class Client(asyncio.Protocol):
        def connection_made(self, transport: Any) -> None:
            self.transport = transport

        def data_received(self, data: bytes) -> None:
            for m in codec.feed(data):
                if m.get_type() == "LOCAL_POSITION_NED":
                    sp = mc.setpoint_body_velocity(codec, m.time_boot_ms, 1, 1, 0.0, 0.0)
                    self.transport.write(codec.encode(sp))

    transport, _ = await loop.create_connection(Client, host, int(port))
    for name in ("LOCAL_POSITION_NED", "ATTITUDE"):
        msg_id = getattr(mav, f"MAVLINK_MSG_ID_{name}")
        transport.write(
            codec.encode(
                codec.mav.command_long_encode(
                    1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / rate_hz, 0, 0, 0, 0, 0
                )
            )
        )
    await asyncio.Event().wait()  # until terminated


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else 50.0))
