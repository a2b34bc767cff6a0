name: curve
description: Four-lane road through a 120 m right-hand bend.
duration: 60
camera: {f: 950, height: 9, tilt_deg: 11, image_size: [1280, 720], lat: 48.15, lon: 11.6, azimuth_deg: 300}
layout: {kind: curve, params: {lanes_per_direction: 2, radius: 120, angle_deg: 70, lead_in: 45, lead_out: 120, start: -25}, origin: [4.0, 0.0]}
traffic:
  flows:
    - {lanes: [N1, N2], rate_vph: 650, speed: [17, 23]}
    - {lanes: [S1, S2], rate_vph: 650, speed: [17, 23]}
render: {noise: 2.0, sun_elevation_deg: 30, sun_azimuth_deg: 250}
