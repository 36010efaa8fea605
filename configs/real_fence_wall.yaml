# Issue 15's measured layout on ArduPilot Rover SITL with its proximity sensor (PRX1_TYPE 10),
# which measures distances to the uploaded fence only, by a bisection along each of eight
# rays (../shared/REAL-SITL.md): a straight path north at 3 m/s, a 5 m exclusion circle
# centred 1.5 m right of the path at 70 m, and the inclusion fence's north wall at 80 m
# across the path (its other walls 30 m away, beyond the scanner's 20 m). The reference goes
# on past the wall: the rover must pass the circle with clearance >= d_saf and then stop
# before the wall, never entering either. sitl.proximity: ardupilot makes the built-in SITL
# search the fence as the real sensor does. `make real` uploads the obstacles as the fence.
name: real_fence_wall
description: straight path at 3 m/s, 5 m circle 1.5 m off it at 70 m, fence wall at 80 m
reference:
  mode: path
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: 0}
  spacing_m: 0.25
  segments:
    - {duration_s: 50, speed_m_s: 3, yaw_rate_rad_s: 0}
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
  - circle: {centre_m: [70, 1.5], radius_m: 5}
  - inclusion: {vertices_m: [[-30, -30], [80, -30], [80, 30], [-30, 30]]}
sitl:
  proximity: ardupilot
sim: {rate_hz: 25, duration_s: 50}
service: {telemetry_rate_hz: 25, anchor: start}
