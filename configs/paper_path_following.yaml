# Paper Sec. 4.2, path following on the path of eq. 20 (Fig. 9), v_r = 20.
# Reconstructed: the order of eq. 20's values (scrambled in the text) and Sr(0) = (0, 0, pi/2).
# The vehicle starts on the path. VF: k = 0.1, c = 2 sqrt(k). NLGL: L1 = 0.6 r, r = 200.
name: paper_path_following
description: path of eq. 20, closest-point reference, against NLGL with L1 = 120 m
reference:
  mode: path
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  spacing_m: 0.5
  segments:
    - {duration_s: 4, speed_m_s: 20, yaw_rate_rad_s: 0}
    - {duration_s: 26, speed_m_s: 20, yaw_rate_rad_s: -0.1}
    - {duration_s: 30, speed_m_s: 20, yaw_rate_rad_s: 0.1}
    - {duration_s: 20, speed_m_s: 20, yaw_rate_rad_s: 0.1 + 0.1*sin(2*pi*(t - 60)/80)}
    - {duration_s: 10, speed_m_s: 20, yaw_rate_rad_s: 0.2}
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: pi/2, speed_m_s: 20}
guidance:
  law: vf
  form: paper          # the paper's exact law (eqs. 3-7): heading, v + dT Ff, no lead
  k: 0.1
  c: 2*sqrt(0.1)
  centripetal: true
  nlgl: {l1_m: 120}
  pure_pursuit: {lookahead_m: 120}
sim: {rate_hz: 50, duration_s: 90}
