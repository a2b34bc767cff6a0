name: wrong_way
description: A wrong-way driver heads at oncoming traffic in its lane and swerves back at TTC 1.5 s.
duration: 20
camera: {f: 1000, height: 10, tilt_deg: 12, image_size: [1280, 720], lat: 48.137, lon: 11.575, azimuth_deg: 20}
layout: {kind: straight, params: {lanes_per_direction: 2, length: 320, start: -30}, origin: [4.0, 0.0]}
traffic:
  auto_lane_change: false
  flows:
    - {lanes: [N2, S2], rate_vph: 500, speed: [20, 25]}
vehicles:
  - {id: 1, class: car, route: [S1], t: 0.0, s: 0, speed: 22, scripted: true}
  - {id: 2, class: van, route: ["~S1"], t: 0.0, s: 40, speed: 16, scripted: true,
     events: [{kind: lane_change, t: 5.0, to: N1, duration: 2.0}]}
design:
  - {kind: ttc, a: 1, b: 2, target: 1.5}
