# The paper's obstacle scenario (Sec. 4.3) at rover scale: the curve of rover_curve.yaml at
# 5 m/s with a circular obstacle of radius 25 m at (100, 62.5) (the paper's, divided by 4)
# across it, seen only through the distance sensors, on the ardupilot-rover preset.
# The vehicle starts on the reference.
name: rover_obstacle
description: curve at 5 m/s around a 25 m obstacle, rover preset, obstacle from sensors
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  segments:
    - {speed_m_s: 5, yaw_rate_rad_s: -0.1*sin(pi*t/30)}
vehicle:
  preset: ardupilot-rover
  start: {x_m: 0, y_m: 0, heading_rad: pi/2, speed_m_s: 5}
  limits: {speed_max_m_s: 7}
guidance:
  law: vf
  k: 0.4
  c: 2*sqrt(0.4)
  centripetal: true
  feedforward: reference-acceleration
avoidance:
  enabled: true
  k_o: 6
  d_saf_m: 5
  scanner: {fov_rad: pi, beams: 181, range_m: 50}
obstacles:
  - circle: {centre_m: [100, 62.5], radius_m: 25}
sitl:
  obstacle_distance: {max_m: 50}
sim: {rate_hz: 25, duration_s: 150}
service: {telemetry_rate_hz: 25}
