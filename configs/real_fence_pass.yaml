# An exclusion zone the ArduPilot SITL's proximity sensor (PRX1_TYPE 10) does see, on a
# path that goes on past it. That sensor bisects each ray on "is this point outside the
# fence or inside an exclusion zone" (../shared/REAL-SITL.md): it finds a zone in open
# ground only when a midpoint happens to fall in it, but where the taken space along the ray
# is one piece from the zone on, it finds the zone's near edge every time. Here the
# inclusion fence's east wall comes in as a wedge (its sides rising 0.8 m east per metre
# north and south, gentler than the 45-degree rays) to a point 6 m right of the path at
# 60 m, and a 3.5 m exclusion circle sits on that point, 1 m right of the path: a ray from
# the path at 45 or 90 degrees to the right that meets the wedge stays in it up to the east
# wall, and one that meets the circle's upper side runs on into the wedge. The path runs on
# north to 165 m: the rover must pass the circle with clearance >= d_saf and be back within
# 0.5 m of the path within 15 s.
name: real_fence_pass
description: straight path at 3 m/s past a 3.5 m circle 1 m off it, on the point of a fence wedge
reference:
  mode: path
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: 0}
  spacing_m: 0.25
  segments:
    - {duration_s: 55, speed_m_s: 3, yaw_rate_rad_s: 0}
vehicle:
  preset: ardupilot-rover
  start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 0}
guidance:
  law: vf
  k: 1.5
  c: 2*sqrt(1.5)
  centripetal: true
  feedforward: reference-acceleration
avoidance:
  enabled: true
  d_saf_m: 3
  # a car round what it sees: the spring pulls to the nearest line 2 d_saf clear of every
  # point, at most 20 m off the path (a 45-degree arc at 17 m reaches 6.5 m to each side), in
  # place of the paper's push, which swung the car 73 degrees off and braked it to a creep
  detour_max_m: 20
  scanner: {fov_rad: pi, beams: 181, range_m: 20}
  # the SITL's sensor searches one ray per sector by bisection, which may read past what the
  # ray crosses: a far reading frees nothing, and each reading's arc is kept for 10 s
  sector_free: none
  sector_memory_s: 10
obstacles:
  - circle: {centre_m: [60, 4.5], radius_m: 3.5}
  - inclusion:
      vertices_m: [[-30, -30], [200, -30], [200, 30], [90, 30], [60, 6], [30, 30], [-30, 30]]
sitl:
  proximity: ardupilot
sim: {rate_hz: 25, duration_s: 55}
service: {telemetry_rate_hz: 25, anchor: start}
