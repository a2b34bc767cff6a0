"""Visibility agrees with an exact ray cast through every road user's triangles."""

from __future__ import annotations

import numpy as np

from calibration.camera import Camera
from calibration.templates import SHAPES
from rsu.sim import render as rd
from rsu.sim.meshes import vehicle_mesh
from rsu.sim.visibility import OCCLUDED, VISIBLE, keypoint_visibility, segment_hits


def test_segment_hits_known_answer():
    tri = np.array([[[0.0, -1, -1], [0.0, 1, -1], [0.0, 0, 1]]])
    d = segment_hits(np.array([-2.0, 0, 0]), np.array([[2.0, 0, 0], [-1.0, 0, 0]]), tri)
    assert d[0] == 2.0 and np.isinf(d[1])


def _queue(rng):
    """A random line of vehicles seen obliquely so that they hide each other."""
    cam = Camera.from_pose(f=float(rng.uniform(600, 1200)), height=float(rng.uniform(4, 12)),
                           tilt=np.radians(rng.uniform(8, 30)), cx=320, cy=240,
                           k1=float(rng.uniform(-3e-7, 0)), image_size=(640, 480))
    insts = []
    y = float(rng.uniform(12, 20))
    h0 = float(rng.uniform(-np.pi, np.pi))
    for k, cls in enumerate(rng.choice(sorted(SHAPES), 4)):
        shape = SHAPES[str(cls)]
        x = float(rng.uniform(-2.5, 2.5))
        insts.append(rd.Instance(vehicle_mesh(shape), rd.pose_matrix(h0 + rng.normal(0, 0.2)),
                                 np.array([x, y, 0.0]), rd.BASE_PALETTE, k))
        y += shape.length + float(rng.uniform(1.0, 4.0))
    return cam, insts


def test_visibility_matches_exact_ray_cast():
    rng = np.random.default_rng(3)
    agree = total = occluded_by_other = 0
    for _ in range(6):
        cam, insts = _queue(rng)
        img = np.zeros((480, 640, 3), np.uint8)
        ids = np.full((480, 640), -1, np.int32)
        depth = rd.rasterize(cam, insts, img, rd.Lighting(), face_ids=ids)
        world_tris = np.concatenate(
            [i.mesh.tris @ i.R.T + i.t for i in insts]
        )
        for inst in insts:
            _uv, vis = keypoint_visibility(cam, inst, depth, (640, 480))
            kw = inst.world_keypoints()
            dist = np.linalg.norm(kw - cam.center, axis=1)
            hit = segment_hits(cam.center, kw, world_tris)
            # Exact: the first surface along the ray is the keypoint itself (within 1 cm)
            # and one of its faces looks at the camera.
            own_tris = inst.mesh.tris @ inst.R.T + inst.t
            hit_own = segment_hits(cam.center, kw, own_tris)
            pts = inst.world_vertices()[[p[0] for p in inst.mesh.polygons]]
            facing = np.sum((inst.mesh.normals @ inst.R.T) * (cam.center - pts), axis=1) > 0
            faces_ok = np.array([facing[list(f)].any() for f in inst.mesh.keypoint_faces])
            exact = faces_ok & (hit >= dist - 0.05)
            for j in np.nonzero(vis > 0)[0]:
                total += 1
                agree += (vis[j] == VISIBLE) == bool(exact[j])
                if vis[j] == OCCLUDED and faces_ok[j] and hit_own[j] >= dist[j] - 0.01:
                    occluded_by_other += 1
    assert total > 150
    assert agree >= 0.97 * total, (agree, total)
    assert occluded_by_other >= 5
