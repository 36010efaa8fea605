# Three rovers whose straight paths cross at one point, 120 degrees apart, each 75 m out at
# 5 m/s: without a force between them all three reach the crossing (100, 100) at t = 15 s.
# Each hears the others' GLOBAL_POSITION_INT (through a router) and keeps d_saf (3 m) from
# them with the velocity-aware repulsion (avoidance.vehicles), then goes back to its path.
# Compare: --set avoidance.vehicles.enabled=false (they collide).
name: fleet_crossing
description: three rovers at 5 m/s on paths crossing at one point, timed to meet there
endpoint: each
body_radius_m: 0.5
duration_s: 40
defaults:
  reference: {mode: path, shape: waypoints, speed_m_s: 5, spacing_m: 0.25}
  vehicle:
    preset: ardupilot-rover
    limits: {speed_max_m_s: 7}
  guidance: {law: vf, k: 1.5, c: 2*sqrt(1.5), feedforward: reference-acceleration}
  avoidance: {k_o: 6, d_saf_m: 3}
  sim: {rate_hz: 25}
  service: {telemetry_rate_hz: 25}
vehicles:
  - name: north
    mission:
      reference: {waypoints_m: [[25, 100], [175, 100]]}
      vehicle: {start: {x_m: 25, y_m: 100, heading_rad: 0, speed_m_s: 5}}
  - name: southeast
    mission:
      reference: {waypoints_m: [[137.5, 35.048], [62.5, 164.952]]}
      vehicle: {start: {x_m: 137.5, y_m: 35.048, heading_rad: 2*pi/3, speed_m_s: 5}}
  - name: southwest
    mission:
      reference: {waypoints_m: [[137.5, 164.952], [62.5, 35.048]]}
      vehicle: {start: {x_m: 137.5, y_m: 164.952, heading_rad: -2*pi/3, speed_m_s: 5}}
