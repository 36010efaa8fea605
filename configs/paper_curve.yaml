# Paper Sec. 4.1, curve with time-varying curvature (Fig. 8): omega_r(t) = -0.1 sin(pi t / 30).
# Reconstructed: the reference starts at Sr(0) = (0, 0, pi/2). Vehicle S(0) = (100, 0, 0) at v_r.
# Ideal vehicle, no limits, forward only.
name: paper_curve
description: curve with omega_r = -0.1 sin(pi t / 30), k = 0.1, c = 2 sqrt(k)
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  segments:
    - {speed_m_s: 20, yaw_rate_rad_s: -0.1*sin(pi*t/30)}
vehicle:
  start: {x_m: 100, y_m: 0, heading_rad: 0, speed_m_s: 20}
guidance: {law: vf, form: paper, k: 0.1, c: 2*sqrt(0.1), centripetal: true}
sim: {rate_hz: 50, duration_s: 120}
