name: stopped_vehicle
description: A broken-down car stops in the inner lane; traffic behind brakes and changes lanes.
duration: 45
camera: {f: 1000, height: 10, tilt_deg: 12, image_size: [1280, 720], lat: 48.137, lon: 11.575, azimuth_deg: 20}
layout: {kind: straight, params: {lanes_per_direction: 2, length: 320, start: -30}, origin: [4.0, 0.0]}
traffic:
  flows:
    - {lanes: [N1, N2], rate_vph: 700, speed: [18, 24]}
    - {lanes: [S1, S2], rate_vph: 500, speed: [18, 24]}
vehicles:
  - {id: 1, class: car, route: [N1], t: 0.0, s: 40, speed: 15, events: [{kind: stop, t: 3.0, value: 3.0}]}
