# Two rovers on one straight path, driving it in opposite directions at 5 m/s: without a
# force between them they meet head on at (75, 0) at t = 15 s. The velocity-aware repulsion
# sees a miss dead ahead and both keep right (the rule of the road), passing port to port
# d_saf (3 m) apart, then each goes back to the path. Compare:
# --set avoidance.vehicles.enabled=false (they collide).
name: fleet_head_on
description: two rovers head on on one path at 5 m/s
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
  - name: northbound
    mission:
      reference: {waypoints_m: [[0, 0], [150, 0]]}
      vehicle: {start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 5}}
  - name: southbound
    mission:
      reference: {waypoints_m: [[150, 0], [0, 0]]}
      vehicle: {start: {x_m: 150, y_m: 0, heading_rad: pi, speed_m_s: 5}}
