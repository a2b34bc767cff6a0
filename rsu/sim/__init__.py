"""Simulator: rendered roadside-camera scenes with complete ground truth.

API for the edge service and the demo::

    from rsu.sim.simulation import Simulation
    sim = Simulation("intersection", seed=0)       # or a Scenario / YAML path
    for t, image_bgr, truth in sim.frames():       # truth: rsu.sim.truth.FrameTruth
        ...
    sim.camera, sim.conflicts, sim.scenario_truth()

Training crops for the keypoint model: :func:`rsu.sim.crops.iter_crops`.

Modules: ``scenario`` (YAML files, ``scenarios/*.yaml``), ``layouts`` (roads), ``traffic``
(IDM, signals, lane changes, designed misbehaviour), ``meshes`` (low-poly bodies from
``calibration.templates.VehicleShape``), ``render`` (painter's algorithm + face-id depth
buffer, nuisances), ``ground`` (road texture), ``visibility`` (keypoint visibility),
``truth`` (per-frame records, TTC/PET), ``crops`` (training data).
"""
