# A realistic mission: a 5 m/s rover following a waypoint path with rounded corners.
# The vehicle has limits (0-6 m/s, 1 rad/s, 1 m/s^2) and lagged responses, and starts 8 m off
# the path, at rest, facing across it. Positions are local NED (x north, y east), metres.
name: rover_waypoints
description: rover at 5 m/s on a rounded waypoint path, with limits and lags
reference:
  mode: path
  shape: waypoints
  waypoints_m: [[0, 0], [60, 0], [60, 40], [0, 40], [0, 80], [60, 80]]
  corner_radius_m: 10
  speed_m_s: 5
  spacing_m: 0.25
vehicle:
  start: {x_m: -5, y_m: -8, heading_rad: pi/2, speed_m_s: 0}
  limits: {speed_min_m_s: 0, speed_max_m_s: 6, yaw_rate_max_rad_s: 1.0, accel_max_m_s2: 1.0}
  lags: {speed_tau_s: 0.4, yaw_rate_tau_s: 0.25}
guidance:
  law: vf
  k: 0.4
  c: 2*sqrt(0.4)
  centripetal: true
  nlgl: {l1_m: 15}
  pure_pursuit: {lookahead_m: 8}
sim: {rate_hz: 25, duration_s: 70}
