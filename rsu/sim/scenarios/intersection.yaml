name: intersection
description: Signalised four-way intersection with turning traffic and pedestrians on crosswalks.
duration: 90
camera: {f: 900, height: 12, tilt_deg: 20, image_size: [1280, 720], lat: 48.14, lon: 11.58, azimuth_deg: 0}
layout: {kind: intersection, params: {lanes_per_direction: 2, centre_y: 45}}
traffic:
  flows:
    - {lanes: [Nin1, Nin2, Sin1, Sin2], rate_vph: 400, speed: [11, 14]}
    - {lanes: [Ein1, Ein2, Win1, Win2], rate_vph: 300, speed: [11, 14]}
  pedestrian_flows:
    - {crosswalks: [0, 1, 2, 3], rate_ph: 90}
render: {noise: 2.0, sun_elevation_deg: 50, sun_azimuth_deg: 120}
