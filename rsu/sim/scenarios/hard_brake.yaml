name: hard_brake
description: A lead car brakes hard (7 m/s²); the follower reacts late and closes to TTC < 3 s.
duration: 25
camera: {f: 1000, height: 10, tilt_deg: 12, image_size: [1280, 720], lat: 48.137, lon: 11.575, azimuth_deg: 20}
layout: {kind: straight, params: {lanes_per_direction: 2, length: 320, start: -30}, origin: [4.0, 0.0]}
traffic:
  auto_lane_change: false
  flows:
    - {lanes: [N2], rate_vph: 600, speed: [20, 24]}
    - {lanes: [S1, S2], rate_vph: 600, speed: [20, 26]}
vehicles:
  - {id: 1, class: car, route: [N1], t: 0.0, s: 20, speed: 22, reaction: 0.5,
     events: [{kind: hard_brake, t: 6.0, value: 7.0, duration: 2.5}]}
  - {id: 2, class: suv, route: [N1], t: 0.0, s: 0, speed: 22, reaction: 1.2, headway: 0.9}
expect:
  - {kind: ttc, ids: [1, 2], below: 3.0}
