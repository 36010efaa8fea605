# One rover on a straight path at 5 m/s and a round obstacle (2 m radius) crossing it from
# the east at 2 m/s, timed to be where the rover is at t = 15 s. The rover's scanner sees it;
# the tracker (vfmav.tracker) finds it moving and the velocity-aware repulsion passes behind
# it, d_saf (3 m) clear. The paper's static repulsion alone pushes away from where it is, the
# way it is going. Compare: --set avoidance.vehicles.enabled=false.
name: fleet_obstacle
description: a rover at 5 m/s and an obstacle crossing its path at 2 m/s
endpoint: each
body_radius_m: 0.5
duration_s: 40
obstacles:
  - circle: {centre_m: [75, 30], radius_m: 2, velocity_m_s: [0, -2]}
vehicles:
  - name: rover
    mission:
      reference: {mode: path, shape: waypoints, speed_m_s: 5, spacing_m: 0.25,
                  waypoints_m: [[0, 0], [150, 0]]}
      vehicle:
        preset: ardupilot-rover
        start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 5}
        limits: {speed_max_m_s: 7}
      guidance: {law: vf, k: 1.5, c: 2*sqrt(1.5), feedforward: reference-acceleration}
      avoidance:
        enabled: true
        k_o: 6
        d_saf_m: 3
        scanner: {fov_rad: pi, beams: 181, range_m: 40}
      sitl:
        obstacle_distance: {max_m: 40}
      sim: {rate_hz: 25}
      service: {telemetry_rate_hz: 25}
