# Paper Sec. 4.3, obstacle avoidance while tracking the curve of Sec. 4.1 (Fig. 10):
# one circular obstacle of radius 100 at (400, 250); k = 0.1, c = 2 sqrt(k), k_o = 10,
# d_saf = 5, R_d = 200. The laser sees the front half-plane (1-degree beams).
# Reconstructed: Sr(0) = (0, 0, pi/2) (the only obvious start for which the curve runs through
# the obstacle) and the vehicle's start, taken from the curve scenario: S(0) = (100, 0, 0).
name: paper_obstacle
description: curve tracking around a circular obstacle of radius 100 m
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  segments:
    - {speed_m_s: 20, yaw_rate_rad_s: -0.1*sin(pi*t/30)}
vehicle:
  start: {x_m: 100, y_m: 0, heading_rad: 0, speed_m_s: 20}
guidance: {law: vf, form: paper, k: 0.1, c: 2*sqrt(0.1), centripetal: true}
avoidance:
  enabled: true
  k_o: 10
  d_saf_m: 5
  scanner: {fov_rad: pi, beams: 181, range_m: 200}
obstacles:
  - circle: {centre_m: [400, 250], radius_m: 100}
# Live: the paper's repulsion (k_o = 10) turns the vehicle within a control period, so the
# loop cannot absorb delay; past 80 ms of loop age the service stops the vehicle.
service: {loop_delay_max_s: 0.08}
sim: {rate_hz: 50, duration_s: 150}
