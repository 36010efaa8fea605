# The rover_path_following path (the paper's eq. 20 at rover scale: radii 50 m and 25 m, 450 m
# long) driven at 2 m/s instead of 5, for PX4's SIH Ackermann rover: its speed limit
# RO_SPEED_LIM is 3 m/s and it runs some 25% above a commanded speed (2.4-2.7 m/s measured
# when 2 was asked), so 5 m/s is beyond it and 3 would sit on the cap. Same geometry: every
# yaw rate scaled by 2/5 and every duration by 5/2 (225 s).
name: rover_path_following_px4
description: eq. 20 path at 2 m/s (radii 50/25 m), for PX4's SIH Ackermann rover
reference:
  mode: path
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  spacing_m: 0.25
  segments:
    - {duration_s: 10, speed_m_s: 2, yaw_rate_rad_s: 0}
    - {duration_s: 65, speed_m_s: 2, yaw_rate_rad_s: -0.04}
    - {duration_s: 75, speed_m_s: 2, yaw_rate_rad_s: 0.04}
    - {duration_s: 50, speed_m_s: 2, yaw_rate_rad_s: 0.04 + 0.04*sin(2*pi*(t - 150)/200)}
    - {duration_s: 25, speed_m_s: 2, yaw_rate_rad_s: 0.08}
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: pi/2, speed_m_s: 2}
  # PX4's SIH Ackermann rover (airframe 10045): RO_SPEED_LIM 3 m/s, RO_ACCEL_LIM 3 m/s^2,
  # RO_YAW_RATE_LIM 180 deg/s
  limits: {speed_max_m_s: 3, accel_max_m_s2: 3, yaw_rate_max_rad_s: 3.14}
# PX4's estimate on this rover: the heading is smooth but runs 0.03-0.13 rad off the track the
# positions draw, the velocity's direction is right on average but scattered by 0.10-0.16 rad
# (mostly at 0.05-0.2 Hz): the course filter takes the heading plus the 20 s mean of course
# minus heading (raw course, k 1.5, c sqrt(1.5): 0.89 / 0.30 m; filtered: 0.42 / 0.14 m);
# and a drag at half the critical damping lets less of the velocity's scatter into the
# lateral force (k 1.5, c 2 sqrt(1.5): 0.67 / 0.22 m; c sqrt(1.5): 0.39-0.42 / 0.14 m;
# k 3, c sqrt(3): 0.33 / 0.11 m). Measured through `make real`'s PX4 SIH rover.
guidance:
  law: vf
  k: 3
  c: sqrt(3)
  course_filter_s: 20
  centripetal: true
  feedforward: reference-acceleration
  nlgl: {l1_m: 15}
  pure_pursuit: {lookahead_m: 15}
sim: {rate_hz: 25, duration_s: 225}
service: {telemetry_rate_hz: 25}
