# Paper Sec. 4.1, circle (Fig. 7): omega_r = -0.1, v_r = 20, r = 200 m (a left turn in NED).
# Reconstructed: the reference starts at Sr(0) = (0, 0, pi/2). Vehicle S(0) = (100, 100, pi/4)
# at v_r. Ideal vehicle, no limits, forward only.
name: paper_circle
description: circle of radius 200 m, k = 0.1, c = 2 sqrt(k)
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  segments:
    - {speed_m_s: 20, yaw_rate_rad_s: -0.1}
vehicle:
  start: {x_m: 100, y_m: 100, heading_rad: pi/4, speed_m_s: 20}
guidance: {law: vf, form: paper, k: 0.1, c: 2*sqrt(0.1), centripetal: true}
sim: {rate_hz: 50, duration_s: 120}
