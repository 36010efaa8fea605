"""World files: the part of a mission the SITL needs (vehicle, obstacles, ``sitl``), alone.

Validated by the same schema as missions, so every error names the file and the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from vfmav import mission

WORLD_KEYS = ("name", "description", "vehicle", "obstacles", "sitl")
_PLACEHOLDER_REFERENCE = {"segments": [{"duration_s": 1.0, "speed_m_s": 1.0}]}


def load_world(path: str | Path) -> mission.Mission:
    source = str(path)
    try:
        data: Any = mission.load_yaml(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise mission.MissionError(source, "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise mission.MissionError(source, "", f"not UTF-8 text (byte {exc.start})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else ""
        raise mission.MissionError(source, where, "bad YAML") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise mission.MissionError(source, "", "expected a mapping at the top level")
    for key in data:
        if key not in WORLD_KEYS:
            hint = " (a mission file: use --mission)" if key in ("reference", "guidance") else ""
            raise mission.MissionError(
                source,
                str(key),
                f"unknown key in a world file{hint} (known: {', '.join(WORLD_KEYS)})",
            )
    return mission.from_dict({**data, "reference": _PLACEHOLDER_REFERENCE}, source)
