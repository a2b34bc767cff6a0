name: highway
description: Straight six-lane road from a roadside pole, steady traffic in both directions.
duration: 60
camera: {f: 1000, height: 10, tilt_deg: 12, image_size: [1280, 720], lat: 48.137, lon: 11.575, azimuth_deg: 20}
layout: {kind: straight, params: {lanes_per_direction: 3, length: 320, start: -30}, origin: [5.0, 0.0]}
traffic:
  flows:
    - {lanes: [N1, N2, N3], rate_vph: 700, speed: [22, 30]}
    - {lanes: [S1, S2, S3], rate_vph: 700, speed: [22, 30]}
render: {noise: 2.0, sun_elevation_deg: 40, sun_azimuth_deg: 210}
