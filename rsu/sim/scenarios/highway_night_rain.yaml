name: highway_night_rain
description: The highway at night in rain with camera sway, JPEG compression and lens distortion.
duration: 30
camera: {f: 1000, height: 10, tilt_deg: 12, k1: -4.0e-8, image_size: [1280, 720], lat: 48.137, lon: 11.575, azimuth_deg: 20}
layout: {kind: straight, params: {lanes_per_direction: 3, length: 320, start: -30}, origin: [5.0, 0.0]}
traffic:
  flows:
    - {lanes: [N1, N2, N3], rate_vph: 600, speed: [20, 27]}
    - {lanes: [S1, S2, S3], rate_vph: 600, speed: [20, 27]}
render: {night: true, rain: true, fog: 0.004, jpeg_quality: 60, noise: 4.0, sway_deg: 0.15, motion_blur_px: 3}
