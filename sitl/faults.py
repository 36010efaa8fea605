"""A fault-injecting link: loss, delay, jitter, duplication, reordering, bit corruption.

Faults act on whole MAVLink frames, in each direction, on simulated time: a frame delayed
by 50 ms is released when the simulation has advanced 50 ms, so under ``--lockstep`` a run
with faults repeats exactly for a seed. The random draws come from one seeded generator per
direction, in frame order.

``--link-faults loss=0.1,delay_ms=50,jitter_ms=10,duplicate=0.01,reorder=0.01,corrupt=0.01``
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

PROBABILITIES = ("loss", "duplicate", "reorder", "corrupt")


@dataclass(frozen=True)
class LinkFaults:
    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in fields(self))

    @classmethod
    def parse(cls, text: str) -> LinkFaults:
        """``key=value,...``; raises ValueError with a one-line message."""
        known = {f.name for f in fields(cls)}
        values: dict[str, float] = {}
        for item in filter(None, (p.strip() for p in text.split(","))):
            key, sep, raw = item.partition("=")
            if not sep or key not in known:
                raise ValueError(f"{item!r}: expected one of {', '.join(sorted(known))} = number")
            try:
                value = float(raw)
            except ValueError:
                raise ValueError(f"{key}={raw!r} is not a number") from None
            if key in PROBABILITIES and not 0.0 <= value <= 1.0:
                raise ValueError(f"{key}={value:g}: a probability must be in [0, 1]")
            if key not in PROBABILITIES and not 0.0 <= value <= 10_000.0:
                raise ValueError(f"{key}={value:g}: must be in [0, 10000] ms")
            values[key] = value
        return cls(**values)

    def describe(self) -> str:
        return (
            ",".join(
                f"{f.name}={getattr(self, f.name):g}"
                for f in fields(self)
                if getattr(self, f.name) > 0
            )
            or "none"
        )


@dataclass
class FaultCounters:
    frames: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0


class FaultyChannel:
    """One direction. ``push(frame, meta, now_us)`` queues; ``release(now_us, deliver)`` hands
    every frame whose time has come to ``deliver(frame, meta)``, in order."""

    def __init__(
        self, faults: LinkFaults, seed: int, spoiled: Callable[[Any], Any] = lambda meta: meta
    ) -> None:
        """``spoiled(meta)`` gives the meta of a frame once corrupted (the receiver will
        drop it)."""
        self.spoiled = spoiled
        self.f = faults
        self.seed = seed
        self.rngs: dict[int, np.random.Generator] = {}
        self.queue: list[tuple[int, int, bytes, Any]] = []
        self.order = itertools.count()
        self.held: tuple[bytes, Any] | None = None
        self.counters = FaultCounters()

    def _rng(self, kind: int) -> np.random.Generator:
        """One generator per message id: frames sent on wall-clock timers (heartbeats) do not
        shift the faults that poses and setpoints meet, so lockstep runs repeat."""
        rng = self.rngs.get(kind)
        if rng is None:
            rng = self.rngs[kind] = np.random.default_rng((self.seed, kind))
        return rng

    def _delay_us(self, rng: np.random.Generator) -> int:
        jitter = float(rng.uniform(0.0, self.f.jitter_ms)) if self.f.jitter_ms > 0 else 0.0
        return int((self.f.delay_ms + jitter) * 1000.0)

    def push(self, frame: bytes, meta: Any, now_us: int, kind: int = 0) -> None:
        """Queue one frame; ``kind`` (its message id) picks the random stream."""
        f, rng, c = self.f, self._rng(kind), self.counters
        c.frames += 1
        draws = rng.random(4)  # always four draws a frame: one fault does not shift the rest
        if draws[0] < f.loss:
            c.lost += 1
            return
        if draws[1] < f.corrupt and len(frame) > 1:
            bit = int(rng.integers(8, len(frame) * 8))  # never the start byte
            data = bytearray(frame)
            data[bit // 8] ^= 1 << (bit % 8)
            frame = bytes(data)
            c.corrupted += 1
            meta = self.spoiled(meta)
        copies = 2 if draws[2] < f.duplicate else 1
        c.duplicated += copies - 1
        for _ in range(copies):
            if draws[3] < f.reorder and self.held is None:
                self.held = (frame, meta)  # goes out after the next frame
                c.reordered += 1
                continue
            self._queue(frame, meta, now_us, rng)
            if self.held is not None and (frame, meta) != self.held:
                held, self.held = self.held, None
                self._queue(*held, now_us, rng)

    def _queue(self, frame: bytes, meta: Any, now_us: int, rng: np.random.Generator) -> None:
        delay = self._delay_us(rng)
        heapq.heappush(self.queue, (now_us + delay, next(self.order), frame, meta))

    def release(self, now_us: int, deliver: Callable[[bytes, Any], None]) -> None:
        q = self.queue
        while q and q[0][0] <= now_us:
            _, _, frame, meta = heapq.heappop(q)
            deliver(frame, meta)
