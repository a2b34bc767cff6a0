name: red_light
description: A driver runs the red light and crosses 0.9 s after an eastbound car cleared the conflict point.
duration: 50
camera: {f: 900, height: 12, tilt_deg: 20, image_size: [1280, 720], lat: 48.14, lon: 11.58, azimuth_deg: 0}
layout: {kind: intersection, params: {lanes_per_direction: 2, centre_y: 45}}
traffic:
  flows:
    - {lanes: [Sin1, Sin2, Nin1], rate_vph: 300, speed: [11, 14]}
vehicles:
  - {id: 1, class: car, route: [Ein2, E2>E2, Eout2], t: 28.0, s: 10, speed: 13}
  - {id: 2, class: pickup, route: [Nin2, N2>N2, Nout2], t: 0.0, s: 0, speed: 15, scripted: true, ignore_signals: true, ignore_pedestrians: true}
design:
  - {kind: pet, a: 1, b: 2, target: 0.9}
