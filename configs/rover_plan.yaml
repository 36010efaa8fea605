# A mission planned in QGroundControl: plans/rover_square.plan holds the path (a 50 m square
# from home, its last leg stopping 12 m short of the start, at 3 m/s from its
# DO_CHANGE_SPEED) and the geofence, an exclusion circle of 6 m radius in the square's middle
# (a pond: 19 m from the path, beyond the scanner's 15 m). plans/rover_square.waypoints is the
# same mission as Mission Planner saves it (QGC WPL 110: no fence). The waypoints and the
# fence are projected about sitl.home offline and about the autopilot's origin live; this
# file gives the vehicle, the gains and the corner radius. The vehicle starts at home, at
# rest, facing the first leg. sim.duration_s ends the run as the rover brakes to the end.
name: rover_plan
description: a QGroundControl plan (rounded 50 m square, 3 m/s, an exclusion circle) on the rover preset
reference:
  file: plans/rover_square.plan     # or plans/rover_square.waypoints
  corner_radius_m: 8
  spacing_m: 0.25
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
  scanner: {fov_rad: pi, beams: 181, range_m: 15}
sim: {rate_hz: 25, duration_s: 60}
service: {telemetry_rate_hz: 25}
