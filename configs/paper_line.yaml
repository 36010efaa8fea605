# Paper Sec. 4.1, straight line (Fig. 6): omega_r = 0, v_r = 20.
# Reconstructed (see the paper notes): the reference starts at Sr(0) = (0, 0, pi/2).
# Vehicle S(0) = (500, 0, 0) at v_r; the paper gives no initial speed.
# The paper's vehicle: ideal response, no limits; it drives forward only (speed_min 0).
name: paper_line
description: straight line, k = 0.1, c = 2 sqrt(k), vehicle 500 m off and facing away
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  segments:
    - {speed_m_s: 20, yaw_rate_rad_s: 0}
vehicle:
  start: {x_m: 500, y_m: 0, heading_rad: 0, speed_m_s: 20}
guidance: {law: vf, form: paper, k: 0.1, c: 2*sqrt(0.1), centripetal: true}
sim: {rate_hz: 50, duration_s: 120}
