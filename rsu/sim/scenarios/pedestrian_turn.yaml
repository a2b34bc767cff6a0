name: pedestrian_turn
description: A right-turning driver does not yield; a pedestrian steps onto the crosswalk 1.2 s after it passed.
duration: 40
camera: {f: 900, height: 12, tilt_deg: 20, image_size: [1280, 720], lat: 48.14, lon: 11.58, azimuth_deg: 0}
layout: {kind: intersection, params: {lanes_per_direction: 2, centre_y: 45}}
traffic:
  flows:
    - {lanes: [Nin1, Sin1, Sin2], rate_vph: 400, speed: [11, 14]}
  pedestrian_flows:
    - {crosswalks: [0, 1], rate_ph: 60}
vehicles:
  - {id: 1, class: suv, route: [Nin2, N2>E2, Eout2], t: 9.0, s: 45, speed: 11, ignore_pedestrians: true}
pedestrians:
  - {id: 2, crosswalk: 3, t: 0.0, speed: 1.4}
design:
  - {kind: pet, a: 1, b: 2, target: 1.2}
