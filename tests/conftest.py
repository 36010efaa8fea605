"""Shared helpers: missions by name, offline runs with overrides."""

from __future__ import annotations

import subprocess
import sys
from functools import lru_cache
from pathlib import Path
from typing import Any

from vfmav import guidance, mission, sim

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def config(name: str) -> Path:
    return CONFIGS / f"{name}.yaml"


@lru_cache(maxsize=64)
def _run(name: str, overrides: tuple[str, ...], law: str | None) -> sim.SimResult:
    return sim.run(guidance.build(mission.load(config(name), overrides)), law)


def run(name: str, *overrides: str, law: str | None = None) -> sim.SimResult:
    """Fly a mission offline (cached: tests only read results)."""
    return _run(name, tuple(overrides), law)


def metrics(name: str, *overrides: str, law: str | None = None) -> dict[str, Any]:
    return run(name, *overrides, law=law).metrics


def vfmav(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """The CLI as a user runs it (``python -m vfmav.cli``)."""
    return subprocess.run(
        [sys.executable, "-m", "vfmav.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )
