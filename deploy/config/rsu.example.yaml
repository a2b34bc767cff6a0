# Example edge configuration for `rsu run --config /etc/rsu/rsu.yaml` (schema: rsu/config.py).
#
# Every field the schema knows is listed here with a comment; delete what you keep at its
# default. Unknown or misspelt fields are rejected at start-up with the field's name, and
# `rsu doctor --config /etc/rsu/rsu.yaml` checks camera, models, clock, disk and network
# before you start the service. Units: metres, seconds, degrees, pixels unless stated.

# This unit's id: letters, digits, '_' and '-' (1-64). It is part of every Zenoh key
# (rsu/<rsu_id>/objects ...) and of the server's archive path, so keep it stable; in a
# city deployment its prefix selects the archiver partition (see deploy/zenoh/README.md).
rsu_id: district-a-001
# Wire encoding of messages: json (the contract, readable) or cbor (same fields, smaller).
message_format: json

source:
  # The camera: a video file, rtsp://user:pass@host/path, usb:N (/dev/videoN) or
  # sim:<scenario>. Credentials in an RTSP URI are hidden in logs and status messages.
  uri: rtsp://rsu:change-me@192.168.10.20:554/stream1
  # Seed of a sim: source (ignored for real cameras).
  sim_seed: 0
  # First reconnect delay after the camera drops, s; doubles on every failed attempt...
  backoff_initial_s: 0.5
  # ...up to this longest delay, s.
  backoff_max_s: 30.0
  # Live cameras: always process the newest frame and count the ones skipped while the
  # pipeline was busy (metric rsu_source_stale_dropped_total), rather than fall behind.
  latest_only: true

preprocess:
  # Contrast enhancement (CLAHE on the L channel): auto = only when the scene is dark.
  clahe: auto
  # Mean luminance (0-255) below which `auto` counts the scene as dark.
  dark_luminance: 60.0
  # Register every frame to a reference frame against pole sway (costs ~5-17 ms/frame).
  stabilize: false

detector:
  # KIND[:MODEL]: motion (weight-free), fastestdet[:PATH], yolo:PATH (ultralytics ONNX
  # export), centernet[:PATH] (shipped, trained on the simulator only: demos and tests,
  # not real cameras). See deploy/JETSON_PI.md for the choice by hardware.
  spec: fastestdet:/var/lib/rsu/models/FastestDet.onnx
  # Minimum detection confidence 0-1; null = the detector's own default.
  conf_threshold: null
  # Run the detector only where the motion detector sees motion (saves CPU on quiet roads).
  motion_gate: true
  # onnxruntime threads of a network detector; null = half the cores with `ahead`, else
  # one per core.
  threads: null
  # Detect the next frame in a worker thread while the current one is tracked, localised
  # and published (one frame of look-ahead; 2-core bench: 31 -> 43 fps).
  ahead: true
  # Region of interest, image pixels [x, y] (at least 3 vertices); null = whole frame.
  # Detections whose bottom-centre falls outside are dropped.
  roi_polygon:
    - [0, 200]
    - [1280, 200]
    - [1280, 720]
    - [0, 720]

keypoints:
  # Run the 12-keypoint network on vehicle boxes (feeds self-calibration and localisation).
  enabled: true
  # ONNX model path; null = the model shipped in the package (keypoints/models/):
  # keypoints.onnx, or with the shipped simulator-trained `centernet` detector its
  # companion keypoints_sim.onnx (fine-tuned on simulated scenes; not for real footage).
  model: null
  # onnxruntime threads of the keypoint model; null = half the cores with detector.ahead,
  # else 2.
  threads: null
  # Boxes smaller than this (px, shorter side) get no keypoints: too few pixels.
  min_box_px: 16.0
  # Re-cropped keypoint passes on the box the previous pass's keypoints imply (fixes loose
  # detector boxes): calibration = only for vehicles due to feed the self-calibration
  # (cheap), all = every vehicle (1 + refine_passes times the keypoint time), off.
  refine: calibration
  # How many re-cropped passes (1-4): the second one halved the self-calibration's
  # focal-length bias on learned-detector boxes.
  refine_passes: 2
  # Keypoints inside the box of a nearer road user (a vehicle queued behind another gets
  # the nearer one's wheels and lights), or on the image edge the vehicle's box is cut by:
  # drop_visible = drop those the network calls visible, drop = drop all of them,
  # keep = keep them.
  occluded: drop_visible
  # Check the network's class votes against the vehicle's shape: twice a second per track
  # every class template is fitted to its keypoints and the fits' likelihoods join the
  # votes (simulated intersection, CenterNet boxes: class accuracy 0.70 -> 0.83).
  class_from_fit: true
  # Keypoint budget: at most this many vehicles per frame (longest-waiting first; the
  # others coast on their ground filter for the frame); null = all, every frame.
  max_per_frame: 4

calibration:
  # self: calibrate from passing vehicles (no survey needed); fixed: use `fixed` below.
  mode: self
  # A surveyed camera, used only when mode is fixed (may be null otherwise).
  fixed:
    # Focal length, px.
    f_px: 1100.0
    # Camera height above the road surface, m.
    height_m: 8.5
    # Optical axis below the horizon, deg (positive looking down).
    tilt_deg: 18.0
    # Roll about the optical axis, deg (positive: the horizon's right end drops).
    roll_deg: 0.0
    # Principal point x, px; null = the image centre.
    cx: null
    # Principal point y, px; null = the image centre.
    cy: null
    # Tsai radial distortion, 1/px^2 (0 = none).
    k1: 0.0
  # Vehicle template JSON (DESIGN.md "Template file"); null = the built-in classes.
  template: null
  # Visible keypoints an observation needs before it feeds the solver (4-12).
  min_keypoints: 6
  # At most one observation per track per this many seconds (decorrelates samples).
  observe_every_s: 0.5
  # Period of the background refinement, s.
  refine_every_s: 2.0
  # Refine on the processing thread every refine_every_s of frame time (a file then gives
  # the same cameras on every run; each solve holds up the frames); null = inline for a
  # file or simulated source not paced in real time, in the background for cameras and
  # paced sources (rsu demo).
  inline: null
  # Keypoint noise the solver assumes, as a fraction of each vehicle's keypoint extent
  # (floor 1.5 px); 0 = 1.5 px for every vehicle.
  keypoint_noise_fraction: 0.02
  # Camera-moved test: the newest vehicles' median keypoint residual above this multiple
  # of the earlier vehicles'...
  moved_residual_ratio: 2.5
  # ...or their median size factor changed by more than this (log; a zoom; a run of
  # misclassified vehicles reached 0.29 in the demo)...
  moved_size_change: 0.3
  # ...for this many new vehicles in a row. A false alarm discards all but the newest
  # vehicles, so these are loose enough for network keypoints.
  moved_confirm: 5
  # IoU an observation's box needs with the box its keypoints imply (0-1): keypoints of a
  # loosely boxed or hidden vehicle mislead the solver.
  min_box_agreement: 0.7

geo:
  # Camera latitude, WGS84 degrees; null = no lat/lon in messages (metres only).
  lat: 48.858370
  # Camera longitude, WGS84 degrees.
  lon: 2.294481
  # Bearing of the optical axis, degrees clockwise from north (a compass bearing).
  azimuth_deg: 135.0
  # Ellipsoidal height of the ground below the camera, m.
  alt_m: 35.0

tracking:
  # Ground-plane filter: ca (constant acceleration), cv (constant velocity), imm (the
  # two mixed by how well each predicts: better speeds, later on turns) or baseline
  # (seed-003: every 5th frame, moving average of 3).
  ground_model: ca
  # Its process noise: white-noise jerk (ca, m²/s⁵) or acceleration (cv, m²/s³), for imm
  # a factor on its two models' (0.1 and 3.0); null = the filter's default (ca 1.0, cv 2.0).
  process_noise: null
  # Drop a track not seen for this long, s (by the frames' times, whatever the frame rate).
  max_age_s: 1.0
  # ByteTrack first-stage detection score; null = the detector's recommendation
  # (centernet 0.3), else 0.5.
  high_threshold: null
  # Second-stage minimum score (low boxes only keep tracks alive); null = the detector's
  # recommendation (centernet 0.15), else 0.1.
  low_threshold: null
  # Score a detection needs to start a track; null = the detector's recommendation
  # (centernet 0.45), else high_threshold + 0.1.
  new_track_threshold: null
  # A detection overlapping a box a confirmed track claimed in the same frame by this IoU
  # or more starts no track (a detector's second peak on a vehicle already tracked would
  # become a duplicate); null = off.
  new_track_max_iou: 0.3
  # ... unless it scores at least this many times the box it overlaps: a second peak is
  # weaker than its vehicle's own, while a car stopped in front of a tracked one, less
  # hidden, often scores higher; null = no exception.
  new_track_outscore: 1.2
  # A lost track is taken up again only by a detection whose box area is within this
  # factor of its predicted box (a bus's lost track, left where the bus stood, would take
  # the car queued behind); null = off.
  lost_max_area_ratio: 2.0
  # A track whose box bottom-centre stayed within still_px (stabilised image pixels) for
  # still_window_s stands still: its ground filter is told its velocity is zero, so the
  # jitter of its ground fixes makes no speed (and a queue of stopped cars no conflicts).
  # null = off. 2 px suits 1280x720; scale it with the image.
  still_px: 2.0
  # Length of that test's window, s.
  still_window_s: 1.0
  # Standing still: at least this share of the window's bottom-centres within still_px / 2
  # of their median (a box the detector shifts for a frame or two does not make a parked
  # vehicle move); 1 = all of them within still_px of each other.
  still_inlier_fraction: 0.8
  # ... or stands still by its pixels: the grey-level patch under the place of its box a
  # still window ago, phase-correlated with the same place now, shifted by at most this
  # many image pixels (a learned detector's box of a stopped vehicle can jump between
  # two shapes; its pixels do not). null = the box test alone.
  still_patch: 1.5
  # Both standing-still tests judge a track only where their pixel tolerance spans at most
  # this much ground at its box's foot, m: far out a pixel is metres of road, and a
  # vehicle closing slowly in the picture would be held still. null = at every range.
  still_max_m: 2.0
  # A vehicle without a keypoint fit whose box's bottom lies inside (or on the top edge
  # of) a nearer road user's box has its wheels hidden: the box's bottom edge is the
  # other one's outline. drop = no fix from that box (the track coasts half a second,
  # its speed not sent, then goes out without a position); box = placed by that edge
  # like any box.
  hidden_foot: drop
  # A track slower than this (m/s) also gets the velocity its picture shows: the image
  # displacement of the texture under its box over 0.4 s, measured by phase correlation
  # (the box's own jitter drops out), carried to the ground through the plane at 0.45 of
  # the vehicle's height. null = off.
  patch_velocity_max_mps: 6.0
  # A ground filter whose fixes have all been outside its innovation gate for this long
  # starts again at the latest fix (a track that took over another road user would only
  # creep towards it, metres off for seconds); null = off.
  filter_reset_s: 0.5
  # An object whose filter gives its speed a σ above this (m/s) is sent without speed,
  # heading and acceleration: null, not known yet (a track just taken up, a filter just
  # restarted). null = always sent.
  report_speed_max_std_mps: 1.5
  # Send the speed of an object whose filter is gating its fixes (they disagree with it
  # beyond 3 sigma: a track that slid onto another road user, a manoeuvre, outliers).
  # false: sent without speed, as an unknown one. The safety stage uses it either way.
  report_disputed_speed: false

safety:
  # How far ahead road users are extrapolated, s (at least the longest TTC threshold).
  horizon_s: 5.0
  # Extrapolation for TTC/PET: cv, ca (seed 000's generalised TTC) or both (earlier contact).
  motion_model: cv
  # Under ca a braking road user stops instead of reversing.
  stop_at_rest: true
  # TTC at or below this: warning, s.
  ttc_warning_s: 3.0
  # TTC at or below this: critical, s (not above ttc_warning_s).
  ttc_critical_s: 1.5
  # TTC at or below this: info, s (not below ttc_warning_s); null = no info level.
  ttc_info_s: null
  # A TTC warning needs a contact certain within horizon_s for any relative-velocity error up
  # to this (the reported TTC is the nominal one), m/s.
  ttc_velocity_margin_mps: 0.3
  # A predicted PET counts only when the second user reaches the conflict area within
  # this, s (not above horizon_s).
  pet_horizon_s: 3.0
  # A pair's TTC / PET condition must hold this many consecutive frames before it warns.
  confirm_frames: 3
  # TTC warnings for boxes that overlap now (a collision no warning can prevent or, far
  # more often, queued neighbours touching through a far vehicle's depth error).
  warn_on_overlap: false
  # A pair warns only once its boxes were seen apart on this many frames (two tracks on
  # one truck split in two boxes never are). 0: no check.
  min_apart_frames: 1
  # Road users seen for less than this take no part in TTC / PET warnings, s.
  min_track_age_s: 0.5
  # Road users whose filter gives their speed a larger sigma than this take no part in
  # TTC / PET warnings, nor is their heading remembered (a just-restarted filter), m/s.
  max_speed_std_mps: 1.5
  # Below this speed a vehicle keeps the heading it last had at speed, m/s.
  heading_hold_speed_mps: 2.0
  # Slower than this a road user is predicted at rest for TTC / PET, m/s.
  rest_speed_mps: 0.5
  # Post-encroachment time at or below this: warning, s.
  pet_warning_s: 1.5
  # PET at or below this: critical, s; null = PET is never critical.
  pet_critical_s: null
  # Vehicle-pedestrian TTC at or below this: warning, s (seed 004).
  pedestrian_ttc_s: 3.0
  # Vehicle-pedestrian TTC at or below this: critical, s.
  pedestrian_critical_s: 1.5
  # Pairs closing slower than this raise no TTC warning (queues touching through noise), m/s.
  min_relative_speed_mps: 0.5
  # SSAM conflict types: travel directions closer than this are rear-end, deg...
  rear_end_max_deg: 30.0
  # ...further than this are crossing (in between: lane change), deg.
  crossing_min_deg: 85.0
  # Paths closer to parallel than this get no PET, deg.
  pet_min_angle_deg: 10.0
  # Below this speed a road user has no direction of travel, m/s.
  moving_speed_mps: 0.5
  # A warning is valid this long after its frame (valid_until = ts + this), s.
  validity_s: 1.0
  # Speeding means above the zone limit plus this, km/h.
  speeding_tolerance_kmh: 5.0
  # Speeding at or above limit x this is critical.
  speeding_critical_ratio: 1.3
  # Travel at least this far from the lane direction is wrong-way, deg.
  wrong_way_min_deg: 120.0
  # Wrong-way needs at least this speed, m/s.
  wrong_way_min_speed_mps: 2.0
  # Slower than this counts as stopped, m/s...
  stopped_speed_mps: 0.5
  # ...and moving again only above this (hysteresis), m/s.
  stopped_resume_speed_mps: 1.0
  # Stopped this long in a live lane raises a warning, s.
  stopped_after_s: 10.0
  # Zones on the ground plane (scene frame, metres: origin below the camera, y along the
  # view). Where zones overlap the highest priority wins.
  zones:
    # Unique label, reported in warnings.
    - name: northbound
      # Vertices [x, y] in metres (at least 3).
      polygon: [[-7.0, 10.0], [0.0, 10.0], [0.0, 80.0], [-7.0, 80.0]]
      # Higher wins where zones overlap.
      priority: 0
      # Posted limit, km/h; null disables speeding in this zone.
      speed_limit_kmh: 50
      # Lane direction of travel, deg counter-clockwise from +x (90 = along +y);
      # null disables wrong-way in this zone.
      direction_deg: 90
      # true where a stopped vehicle obstructs traffic (not a shoulder or a stop line).
      live_lane: true

zenoh:
  # Publish objects/warnings/calibration/status on Zenoh and answer rsu/<id>/nearby.
  enabled: true
  # peer: talk directly to vehicles and the server; client: go through a router (city).
  # These fields override the same settings of config_file.
  mode: peer
  # Endpoints to connect to (the back office's router or the server's listener).
  connect:
    - tcp/10.0.0.10:7447
  # Endpoints to listen on, so vehicles on the roadside network can connect to this unit.
  listen:
    - tcp/0.0.0.0:7447
  # Discover peers (vehicles) by UDP multicast on the local network.
  multicast_scouting: true
  # A Zenoh JSON5 config to start from (TLS, interfaces, QoS): copy deploy/zenoh/rsu-peer.json5
  # here (the edge image ships it in /usr/share/rsu/zenoh/); null = Zenoh's defaults.
  config_file: /etc/rsu/zenoh.json5

udp:
  # Where each message is also sent as UDP datagrams: unicast, multicast or broadcast.
  targets:
    # Address (a x.x.x.255 address enables broadcast, 224.0.0.0/4 is multicast)...
    - host: 239.20.0.1
      # ...and UDP port.
      port: 5005
  # Largest datagram payload, bytes; bigger messages go as numbered chunks.
  mtu: 1400
  # Multicast hop limit (1 = this network segment only).
  multicast_ttl: 1

security:
  # HMAC-SHA256 key (raw bytes, or hex text) signing every message; null = unsigned.
  # Provisioning: deploy/JETSON_PI.md "Keys for signed messages".
  key_file: /etc/rsu/hmac.key
  # Key identifier carried in each signed message. It must equal rsu_id: the server looks
  # the secret up by key id (auth.hmac_keys) and rejects a message whose rsu_id differs.
  key_id: district-a-001

storage:
  # Edge ring-buffer database (results + JPEG snapshots); the folder must be writable.
  path: /var/lib/rsu/edge.db
  # Keep results this long, h (seed 001: 6 h); the oldest are evicted first.
  retention_h: 6.0
  # Upper bound on stored data, MB (whichever of the two limits comes first).
  max_mb: 2048.0
  # JPEG snapshot period, s (0 = no snapshots).
  snapshot_every_s: 10.0

backhaul:
  # Back-office base URL; null = no back-haul (store-and-forward resends after outages).
  url: http://10.0.0.10:8080
  # Bearer token for the server's HTTP ingest (one of the server's auth.write_tokens).
  token: change-me-ingest-token
  # Messages per ingest request.
  batch: 500
  # Wait after a failed send before retrying, s.
  retry_s: 2.0

metrics:
  # HTTP port for Prometheus /metrics and /healthz; null = off (the container and
  # systemd health checks use 9100).
  port: 9100
  # Address it binds; 0.0.0.0 lets a Prometheus server scrape it over the network.
  host: 0.0.0.0
