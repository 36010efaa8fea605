"""``vfmav demo``: the built-in SITL and the service against it over loopback TCP, the
mission flown to its end, both stopped cleanly. In real time the SITL is a separate
process; in lockstep (where the two take turns anyway) it runs in this process, on the same
event loop, unless asked for as a process: one interpreter's start-up instead of two, and no
wake-up of another process per frame. Either way every byte goes through a real socket and
both codecs."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

from vfmav.guidance import Scenario
from vfmav.mavlink.autopilot import SetpointForm
from vfmav.mavlink.codec import Signing
from vfmav.mavlink.link import endpoint
from vfmav.service import GuidanceService, Options

log = logging.getLogger(__name__)
SITL_START_TIMEOUT_S = 30.0


@dataclass
class DemoResult:
    service: GuidanceService
    metrics: dict[str, Any]
    sitl_returncode: int | None


async def start_sitl(
    mission: str,
    overrides: Sequence[str],
    lockstep: bool,
    speedup: float,
    extra: Sequence[str] = (),
) -> tuple[Any, str]:
    """Start ``python -m sitl`` on an ephemeral TCP port; return (process, tcp:HOST:PORT)."""
    cmd = [
        sys.executable,
        "-m",
        "sitl",
        *sitl_command(mission, overrides, lockstep, speedup, extra),
    ]
    proc = await asyncio.create_subprocess_exec(*cmd, stdout=asyncio.subprocess.PIPE)
    assert proc.stdout is not None
    try:
        line = await asyncio.wait_for(proc.stdout.readline(), SITL_START_TIMEOUT_S)
    except TimeoutError:
        proc.kill()
        raise RuntimeError("the SITL did not start") from None
    if not line:
        await proc.wait()
        raise RuntimeError(f"the SITL exited with status {proc.returncode}")
    info = json.loads(line)
    tcp = next(e for e in info["endpoints"] if e.startswith("tcpin:"))
    return proc, "tcp:" + tcp.split(":", 1)[1]


async def stop_sitl(proc: Any) -> int | None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        try:
            await asyncio.wait_for(proc.wait(), 10.0)
        except TimeoutError:
            proc.kill()
            await proc.wait()
    return int(proc.returncode) if proc.returncode is not None else None


def sitl_command(
    mission: str, overrides: Sequence[str], lockstep: bool, speedup: float, extra: Sequence[str]
) -> list[str]:
    """The SITL's command-line arguments (after ``python -m sitl``)."""
    cmd = ["--mission", mission, "--endpoint", "tcpin:127.0.0.1:0", *extra]
    for item in overrides:
        cmd += ["--set", item]
    return cmd + (["--lockstep"] if lockstep else ["--speedup", str(speedup)])


class InProcessSitl:
    """The SITL's server on this event loop (see the module text)."""

    def __init__(self, server: Any, task: asyncio.Task[None]) -> None:
        self.server = server
        self.task = task
        self.returncode: int | None = None

    @classmethod
    async def start(cls, argv: Sequence[str]) -> tuple[InProcessSitl, str]:
        from sitl.__main__ import UserError, create_parser, load, open_server, run_server

        try:
            args = create_parser().parse_args(list(argv))
            server = await open_server(args, load(args))
        except (UserError, SystemExit) as exc:
            raise RuntimeError(f"the SITL did not start: {exc}") from None
        tcp = next(e.description for e in server.endpoints if e.description.startswith("tcpin:"))
        task = asyncio.create_task(run_server(server))
        return cls(server, task), "tcp:" + tcp.split(":", 1)[1]

    async def stop(self) -> int:
        """Stop it; 0 when it ended cleanly, 1 when it failed or had to be cancelled."""
        self.server.stopped.set()
        self.returncode = 0
        try:
            await asyncio.wait_for(self.task, 10.0)
        except (TimeoutError, asyncio.CancelledError):
            self.returncode = 1
        except Exception:
            log.exception("the in-process SITL failed")
            self.returncode = 1
        return self.returncode


async def run_demo(
    scenario: Scenario,
    mission_path: str,
    overrides: Sequence[str],
    lockstep: bool,
    speedup: float,
    out: FsPath | None,
    link_faults: str = "",
    signing: tuple[str, Signing] | None = None,
    autopilot: str = "ardupilot",
    setpoint_form: SetpointForm | None = None,
    sitl_process: bool = False,
) -> DemoResult:
    """``signing``: (key file, its configuration): the SITL reads the same file.
    ``autopilot``: the SITL's personality (and the service's profile); ``setpoint_form``
    overrides the profile's form. ``sitl_process``: run a lockstep SITL as a child process
    too (real time always is one)."""
    extra = ["--link-faults", link_faults] if link_faults else []
    extra += ["--autopilot", autopilot]
    if signing is not None:
        extra += ["--signing-key", os.path.abspath(signing[0])]
    proc: Any
    if lockstep and not sitl_process:
        proc, conn = await InProcessSitl.start(
            sitl_command(mission_path, overrides, lockstep, speedup, extra)
        )
    else:
        proc, conn = await start_sitl(mission_path, overrides, lockstep, speedup, extra)
    service = GuidanceService(
        scenario,
        endpoint(conn),
        Options(
            autopilot=autopilot,
            setpoint_form=setpoint_form,
            arm=True,
            set_mode=True,
            out=out,
            disarm_at_end=True,
            time_scale=1.0 if lockstep else speedup,
            signing=signing[1] if signing is not None else None,
        ),
    )
    try:
        await service.run()
    finally:
        code = await (proc.stop() if isinstance(proc, InProcessSitl) else stop_sitl(proc))
    return DemoResult(service, service.metrics(), code)
