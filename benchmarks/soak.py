"""`make soak`: `vfmav run` as a user runs it, for hours of simulated time, memory watched.

The built-in SITL runs in lockstep as one child process and ``python -m vfmav.cli run`` as
another, nothing patched. At each of the service's status lines (every STATUS_PERIOD_S wall
seconds) its simulated time is read and its resident memory (VmRSS) sampled. Progress goes
to stderr; a JSON summary to stdout at the end: RSS at 10 simulated minutes and at each
simulated hour, the growth while the mission runs after the first 10 minutes, wall time,
speed-up, the service's exit status and last lines, the sizes of the files it wrote.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vfmav.demo import start_sitl, stop_sitl  # noqa: E402

MISSION = """
name: soak_circle
description: a 5 m/s rover circling for hours at 50 Hz
reference:
  mode: path
  shape: circle
  circle: {centre_m: [0, 50], radius_m: 50, clockwise: true, start_angle_rad: pi}
  speed_m_s: 5
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: 0}
  limits: {speed_max_m_s: 7, yaw_rate_max_rad_s: 1.0, accel_max_m_s2: 2}
  lags: {speed_tau_s: 0.1, yaw_rate_tau_s: 0.1}
ESTIMATE
guidance: {k: 0.4, c: 2*sqrt(0.4)}
sitl:
  seed: 11
service: {telemetry_rate_hz: RATE, status_period_s: STATUS}
sim: {rate_hz: RATE, duration_s: DURATION}
"""
ESTIMATE = (
    "  estimate: {position_noise_m: 0.05, velocity_noise_m_s: 0.02, heading_noise_rad: 0.005}\n"
)
FAULTS = "loss=0.05,delay_ms=20,jitter_ms=10,duplicate=0.01,reorder=0.01,corrupt=0.01"
RATE_HZ = 50
STATUS_PERIOD_S = 1.0  # wall seconds between the service's status lines (its t is read)
SETTLE_S = 600.0  # memory growth is judged after the first 10 simulated minutes
GROWTH_LIMIT_MB = 5.0
STOP_TIMEOUT_S = 30.0
TAIL_LINES = 12
STATUS = re.compile(r"\[(\w+)\] .*\| t ([0-9.]+)/([0-9.]+) s \|")


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB), NaN once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


@dataclass
class Soak:
    """What has been seen of the run so far (the summary is built from it)."""

    duration_s: float
    mission: Path
    out: Path | None
    faults: str
    noise: bool
    command: list[str] = field(default_factory=list)
    t_wall0: float = field(default_factory=time.monotonic)
    sim_t_s: float = 0.0
    phase: str = "connect"
    pid: int = 0
    samples: list[dict[str, Any]] = field(default_factory=list)
    tail: collections.deque[str] = field(
        default_factory=lambda: collections.deque(maxlen=TAIL_LINES)
    )
    stdout: list[str] = field(default_factory=list)
    service_exit: int | None = None
    sitl_exit: int | None = None
    interrupted: bool = False
    error: str | None = None

    def wall_s(self) -> float:
        return time.monotonic() - self.t_wall0

    def csv_bytes(self) -> int | None:
        if self.out is None:
            return None
        sizes = [p.stat().st_size for p in self.out.glob("*.csv")]
        return sum(sizes) if sizes else None

    def sample(self) -> dict[str, Any]:
        csv = self.csv_bytes()
        s = {
            "wall_s": round(self.wall_s(), 1),
            "sim_t_s": self.sim_t_s,
            "phase": self.phase,
            "rss_mb": round(rss_mb(self.pid), 2),
            "csv_mb": round(csv / 1e6, 3) if csv is not None else math.nan,
        }
        self.samples.append(s)
        return s

    def active(self) -> list[dict[str, Any]]:
        """The samples taken while the mission ran (not the writing of results after it)."""
        return [s for s in self.samples if s["phase"] == "active" and s["rss_mb"] > 0]

    def rss_at(self, t_s: float) -> tuple[float, float] | None:
        """(simulated t, RSS) of the first sample of the mission at or after ``t_s``."""
        s = next((s for s in self.active() if s["sim_t_s"] >= t_s), None)
        return (s["sim_t_s"], s["rss_mb"]) if s else None

    def summary(self, with_samples: bool) -> dict[str, Any]:
        wall = self.wall_s()
        settle = SETTLE_S if self.duration_s >= 2 * SETTLE_S else self.duration_s / 2
        marks = [settle] + [3600.0 * h for h in range(1, int(self.duration_s // 3600) + 1)]
        at: dict[str, Any] = {}
        for m in marks:
            hit = self.rss_at(m)
            at[f"{m:g} s"] = {"t_s": hit[0], "rss_mb": hit[1]} if hit else None
        base = self.rss_at(settle)
        active = self.active()
        later = [s["rss_mb"] for s in active if base and s["sim_t_s"] >= base[0]]
        growth = round(max(later) - base[1], 2) if base and later else None
        streamed = [s["csv_mb"] for s in active if s["csv_mb"] > 0]
        files = (
            {p.name: p.stat().st_size for p in sorted(self.out.iterdir()) if p.is_file()}
            if self.out is not None and self.out.is_dir()
            else {}
        )
        result: dict[str, Any] = {
            "command": self.command,
            "mission": str(self.mission),
            "planned_s": self.duration_s,
            "simulated_s": self.sim_t_s,
            "telemetry_rate_hz": RATE_HZ,
            "link_faults": self.faults or None,
            "noisy_estimate": self.noise,
            "wall_s": round(wall, 1),
            "speedup": round(self.sim_t_s / wall, 1) if wall > 0 else None,
            "rss_mb_at": at,
            "rss_mb_last_in_mission": active[-1]["rss_mb"] if active else None,
            "rss_mb_max_in_mission": max((s["rss_mb"] for s in active), default=None),
            "rss_mb_max": max((s["rss_mb"] for s in self.samples if s["rss_mb"] > 0), default=None),
            "baseline_t_s": settle,
            "growth_after_baseline_mb": growth,
            "growth_within_5_mb": growth is not None and growth <= GROWTH_LIMIT_MB,
            "csv_mb_on_disk_during_mission": streamed[-1] if streamed else 0.0,
            "service_exit": self.service_exit,
            "ran": self.service_exit in (0, 4) and not self.interrupted and not self.error,
            "sitl_exit": self.sitl_exit,
            "interrupted": self.interrupted,
            "error": self.error,
            "service_last_lines": list(self.tail),
            "service_stdout": self.stdout[-40:],
            "out": str(self.out) if self.out is not None else None,
            "csv_bytes": self.csv_bytes(),
            "files_bytes": files,
        }
        if with_samples:
            result["samples"] = self.samples
        return result


def progress(state: Soak, s: dict[str, float]) -> None:
    wall = s["wall_s"]
    speed = f"x{state.sim_t_s / wall:.0f}" if wall > 0 else "-"
    csv = f", CSV {s['csv_mb']:.1f} MB" if s["csv_mb"] == s["csv_mb"] else ""
    print(
        f"soak: {state.sim_t_s / 3600:.2f}/{state.duration_s / 3600:g} h simulated, "
        f"wall {time.strftime('%H:%M:%S', time.gmtime(wall))}, {speed}, "
        f"service RSS {s['rss_mb']:.1f} MB{csv}",
        file=sys.stderr,
        flush=True,
    )


async def read_stderr(stream: asyncio.StreamReader, state: Soak, progress_s: float) -> None:
    """Drain the service's stderr: a sample at each status line, its last lines kept, its
    warnings shown."""
    shown = -math.inf
    while line := await stream.readline():
        text = line.decode(errors="replace").rstrip()
        state.tail.append(text)
        m = STATUS.search(text)
        if m:
            state.phase, state.sim_t_s = m.group(1), float(m.group(2))
            s = state.sample()
            if s["wall_s"] - shown >= progress_s:
                progress(state, s)
                shown = s["wall_s"]
        elif "mission complete" in text:
            state.phase = "complete"
        elif " WARNING " in text or " ERROR " in text or text.startswith("vfmav:"):
            print(f"service: {text}", file=sys.stderr, flush=True)


async def read_stdout(stream: asyncio.StreamReader, state: Soak) -> None:
    while line := await stream.readline():
        state.stdout.append(line.decode(errors="replace").rstrip())


async def stop(proc: Any) -> int | None:
    """SIGTERM (the service stops the vehicle and flushes its logs), SIGKILL if it hangs."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        try:
            await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
    return int(proc.returncode) if proc.returncode is not None else None


async def soak(state: Soak, progress_s: float) -> None:
    sitl = svc = None
    readers: list[asyncio.Task[None]] = []
    try:
        extra = ["--link-faults", state.faults] if state.faults else []
        sitl, conn = await start_sitl(str(state.mission), [], True, 1.0, extra)
        state.command = [
            sys.executable,
            "-m",
            "vfmav.cli",
            "run",
            str(state.mission),
            "--connect",
            conn,
            "--arm",
            "--set-mode",
            *(["--out", str(state.out)] if state.out is not None else []),
        ]
        svc = await asyncio.create_subprocess_exec(
            *state.command,
            cwd=ROOT,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        assert svc.stdout is not None and svc.stderr is not None
        state.pid, state.t_wall0 = svc.pid, time.monotonic()
        readers = [
            asyncio.create_task(read_stderr(svc.stderr, state, progress_s)),
            asyncio.create_task(read_stdout(svc.stdout, state)),
        ]
        waiting = asyncio.create_task(svc.wait())
        sitl_waiting = asyncio.create_task(sitl.wait())
        await asyncio.wait({waiting, sitl_waiting}, return_when=asyncio.FIRST_COMPLETED)
        if not waiting.done():
            await asyncio.wait({waiting}, timeout=STOP_TIMEOUT_S)  # it may end on its own
            if not waiting.done():
                state.error = f"the SITL exited first (status {sitl.returncode})"
        sitl_waiting.cancel()
        if waiting.done():
            await asyncio.gather(*readers)  # the service's last lines, up to its exit
    except asyncio.CancelledError:
        state.interrupted = True
        raise
    except Exception as exc:
        state.error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        if svc is not None:
            state.service_exit = await stop(svc)
        for task in readers:
            task.cancel()
        if sitl is not None:
            state.sitl_exit = await stop_sitl(sitl)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--hours", type=float, default=8.0, help="simulated hours (default 8)")
    p.add_argument("--faults", action="store_true", help=f"link faults: {FAULTS}")
    p.add_argument("--noise", action="store_true", help="a noisy position/heading estimate")
    p.add_argument("--no-out", action="store_true", help="run without --out (nothing written)")
    p.add_argument("--progress", type=float, default=10.0, help="wall s between progress lines")
    p.add_argument("--samples", action="store_true", help="print every sample too")
    args = p.parse_args()
    duration_s = round(args.hours * 3600.0, 3)
    folder = ROOT / "out" / "soak"
    folder.mkdir(parents=True, exist_ok=True)
    mission = folder / "soak_circle.yaml"
    mission.write_text(
        MISSION.replace("ESTIMATE\n", ESTIMATE if args.noise else "")
        .replace("RATE", str(RATE_HZ))
        .replace("STATUS", str(STATUS_PERIOD_S))
        .replace("DURATION", str(duration_s)),
        encoding="utf-8",
    )
    out = None if args.no_out else folder / "run"
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)  # a scratch folder: the last soak's files
    state = Soak(duration_s, mission, out, FAULTS if args.faults else "", args.noise)
    code = 0
    try:
        asyncio.run(soak(state, args.progress))
    except KeyboardInterrupt:
        state.interrupted = True
        code = 130
    except Exception:
        code = 1
    if state.samples:
        progress(state, state.samples[-1])
    print(json.dumps(state.summary(args.samples), indent=2))
    if code == 0 and not (state.service_exit in (0, 4) and state.error is None):
        code = 1
    return code


if __name__ == "__main__":
    sys.exit(main())
