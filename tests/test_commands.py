"""COMMAND_LONG transactions against the built-in SITL over a real TCP socket: commands of
one id in flight together each get their own answer (COMMAND_ACK names the id, not which
request it answers, so they run one after the other) or their own time-out; an answer to
another client's command is not ours."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from vfmav.demo import InProcessSitl, sitl_command
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import endpoint
from vfmav.service.shell import CommandError, _Commands

mav = mc.mav
MISSION = "configs/paper_path_following.yaml"
GUIDED, HOLD, NO_SUCH_MODE = 15, 4, 99
SET_MODE = mav.MAV_CMD_DO_SET_MODE
FLAG = float(mc.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)


async def _with_commands(body: Any) -> Any:
    sitl, conn = await InProcessSitl.start(sitl_command(MISSION, [], False, 1.0, []))
    ep = endpoint(conn)
    codec, parser = mc.Codec(255, 190), mc.Codec(0, 0)
    commands = _Commands(lambda m: ep.send(codec.encode(m)), codec, timeout_s=0.3, retries=3)

    def on_data(data: bytes, peer: Any) -> None:
        for m in parser.feed(data):
            if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 1:
                commands.on_ack(m)

    await ep.open(on_data)
    try:
        return await body(commands, sitl.server.ap)
    finally:
        await ep.close()
        await sitl.stop()


def test_overlapping_commands_of_one_id_each_get_their_own_answer() -> None:
    async def body(commands: _Commands, ap: Any) -> None:
        first, second = await asyncio.gather(
            commands.run((1, 1), SET_MODE, FLAG, GUIDED), commands.run((1, 1), SET_MODE, FLAG, HOLD)
        )
        assert (first, second) == (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_ACCEPTED)
        assert ap.mode == HOLD  # in order, and neither sent twice
        assert ap.counters["commands"] == 2
        refused, accepted = await asyncio.gather(
            commands.run((1, 1), SET_MODE, FLAG, NO_SUCH_MODE),
            commands.run((1, 1), SET_MODE, FLAG, GUIDED),
        )
        assert refused == mav.MAV_RESULT_DENIED  # its own answer, not the next one's
        assert accepted == mav.MAV_RESULT_ACCEPTED
        assert ap.mode == GUIDED

    asyncio.run(_with_commands(body))


def test_an_unanswered_command_times_out_alone() -> None:
    async def body(commands: _Commands, ap: Any) -> None:
        lost, answered = await asyncio.gather(
            commands.run((77, 1), SET_MODE, FLAG, GUIDED),  # no system 77: never answered
            commands.run((1, 1), SET_MODE, FLAG, HOLD),
            return_exceptions=True,
        )
        assert isinstance(lost, CommandError)
        assert "not acknowledged after 3 tries" in str(lost)
        assert answered == mav.MAV_RESULT_ACCEPTED
        assert ap.mode == HOLD

    asyncio.run(_with_commands(body))


@pytest.mark.parametrize("command", [SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM])
def test_commands_of_different_ids_overlap(command: int) -> None:
    async def body(commands: _Commands, ap: Any) -> None:
        other = (
            mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            mav.MAVLINK_MSG_ID_ATTITUDE,
            20_000.0,
        )
        params = (FLAG, GUIDED) if command == SET_MODE else (1.0,)
        results = await asyncio.gather(
            commands.run((1, 1), command, *params), commands.run((1, 1), *other)
        )
        assert results == [mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_ACCEPTED]
        assert ap.interval_us["ATTITUDE"] == 20_000

    asyncio.run(_with_commands(body))


def test_an_answer_to_another_clients_command_of_the_same_id_is_not_ours() -> None:
    # GIVEN our mode request in flight, to a system that never answers
    async def body() -> None:
        ours = mc.Codec(255, 190)
        commands = _Commands(lambda m: None, ours, timeout_s=0.3, retries=2)
        autopilot, wire = mc.Codec(1, 1), mc.Codec(0, 0)

        def ack(target: tuple[int, int]) -> Any:
            msg = autopilot.mav.command_ack_encode(SET_MODE, mav.MAV_RESULT_ACCEPTED, 0, 0, *target)
            (decoded,) = wire.feed(autopilot.encode(msg))
            return decoded

        pending = asyncio.ensure_future(commands.run((77, 1), SET_MODE, FLAG, HOLD))
        await asyncio.sleep(0.05)
        # WHEN the autopilot answers a ground station's mode change (it names the GCS)
        commands.on_ack(ack((250, 190)))
        await asyncio.sleep(0.05)
        # THEN ours is still waiting; an answer naming us (or no one: older autopilots) is ours
        assert not pending.done()
        commands.on_ack(ack((255, 190)))
        assert await pending == mav.MAV_RESULT_ACCEPTED
        again = asyncio.ensure_future(commands.run((77, 1), SET_MODE, FLAG, HOLD))
        await asyncio.sleep(0.05)
        commands.on_ack(ack((0, 0)))
        assert await again == mav.MAV_RESULT_ACCEPTED

    asyncio.run(body())
