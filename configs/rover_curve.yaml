# The paper's curve (Sec. 4.1, omega_r = -0.1 sin(pi t / 30)) tracked as a trajectory by a
# 5 m/s rover on the ardupilot-rover preset. The vehicle starts at rest 25 m to the side of the
# reference's start, facing across it: it must accelerate past v_r to catch the reference up,
# then settle on it, which is where a speed channel without anti-windup rides the speed cap.
name: rover_curve
description: paper curve at 5 m/s as a trajectory, rover preset, start at rest 25 m off
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: pi/2}
  segments:
    - {speed_m_s: 5, yaw_rate_rad_s: -0.1*sin(pi*t/30)}
vehicle:
  preset: ardupilot-rover
  start: {x_m: 25, y_m: 0, heading_rad: 0, speed_m_s: 0}
  limits: {speed_max_m_s: 7}
guidance:
  law: vf
  k: 0.4
  c: 2*sqrt(0.4)
  centripetal: true
  feedforward: reference-acceleration
sim: {rate_hz: 25, duration_s: 120}
service: {telemetry_rate_hz: 25}
