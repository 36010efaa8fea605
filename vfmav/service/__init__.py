"""The guidance service: :mod:`~vfmav.service.core` decides (sans I/O),
:mod:`~vfmav.service.shell` talks MAVLink (asyncio)."""

from vfmav.service.core import Phase, ServiceCore
from vfmav.service.shell import CommandError, GuidanceService, Options, ServiceError

__all__ = ["CommandError", "GuidanceService", "Options", "Phase", "ServiceCore", "ServiceError"]
