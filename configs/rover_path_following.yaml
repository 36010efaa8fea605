# The paper's eq. 20 path at rover scale: the same omega_r(t) at v_r = 5 m/s (radii 50 m and
# 25 m, 450 m long), followed by its closest point, on the ardupilot-rover preset (ArduPilot
# Rover's inner loops as measured through GUIDED) with a 2-degree heading-estimate bias.
# Compare: --set guidance.form=paper, --law nlgl (guidance.nlgl.l1_m 15 or 30).
name: rover_path_following
description: eq. 20 path at 5 m/s through the ardupilot-rover inner loops, 2 deg heading bias
reference:
  mode: path
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  spacing_m: 0.25
  segments:
    - {duration_s: 4, speed_m_s: 5, yaw_rate_rad_s: 0}
    - {duration_s: 26, speed_m_s: 5, yaw_rate_rad_s: -0.1}
    - {duration_s: 30, speed_m_s: 5, yaw_rate_rad_s: 0.1}
    - {duration_s: 20, speed_m_s: 5, yaw_rate_rad_s: 0.1 + 0.1*sin(2*pi*(t - 60)/80)}
    - {duration_s: 10, speed_m_s: 5, yaw_rate_rad_s: 0.2}
vehicle:
  preset: ardupilot-rover
  start: {x_m: 0, y_m: 0, heading_rad: pi/2, speed_m_s: 5}
  limits: {speed_max_m_s: 6}
  estimate: {heading_bias_rad: 2*pi/180}
guidance:
  law: vf
  k: 1.5
  c: 2*sqrt(1.5)
  centripetal: true
  feedforward: reference-acceleration
  nlgl: {l1_m: 15}
  pure_pursuit: {lookahead_m: 15}
sim: {rate_hz: 25, duration_s: 90}
service: {telemetry_rate_hz: 25}
