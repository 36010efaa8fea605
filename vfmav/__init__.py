"""vfmav: virtual force guidance for unicycle-like vehicles over MAVLink.

Conventions, stated once for the whole project
-----------------------------------------------
* Units are SI everywhere inside (m, s, rad, m/s, rad/s); names carry the unit
  (``speed_m_s``, ``yaw_rate_rad_s``). MAVLink's cm, mm, deg, cdeg, ms and
  1e7-degree integers are converted in :mod:`vfmav.mavlink.codec` and nowhere else.
* Frame: a right-handed 2-D frame in which heading ``psi`` is measured from the x axis
  toward the y axis and ``omega = dpsi/dt``. MAVLink's local NED frame is such a frame
  (x north, y east, yaw from north toward east), so the unicycle
  ``x' = v cos psi, y' = v sin psi, psi' = omega`` holds in NED with no sign change.
* Body axes: forward ``f = (cos psi, sin psi)``, lateral ``l = (-sin psi, cos psi)``; in NED
  the lateral axis points to the vehicle's RIGHT, and a positive yaw rate turns right
  (the sign MAVLink's ``yaw_rate`` uses).
* Bearings of obstacle points (``bearing_rad``) are measured from the nose, positive to the
  right (clockwise seen from above), like MAVLink's distance sensors. The paper's
  counter-clockwise ``theta_o`` exists only inside :mod:`vfmav.obstacle`.
"""

__version__ = "0.1.0"
