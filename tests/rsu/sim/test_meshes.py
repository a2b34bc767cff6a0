"""Meshes: keypoints coincide with mesh geometry; outward normals; scaling keeps both."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.templates import SHAPES
from rsu.sim.meshes import Layer, Material, pedestrian_mesh, vehicle_mesh


def _on_face(mesh, point, face, tol=1e-9):
    """Point lies in the face's plane and inside its convex polygon."""
    pts = mesh.vertices[mesh.polygons[face]]
    n = mesh.normals[face]
    if abs(np.dot(point - pts[0], n)) > tol:
        return False
    for k in range(len(pts)):
        e = pts[(k + 1) % len(pts)] - pts[k]
        if np.dot(np.cross(e, point - pts[k]), n) < -tol:
            return False
    return True


@pytest.mark.parametrize("cls", sorted(SHAPES))
def test_keypoints_are_the_templates_and_lie_on_their_faces(cls):
    shape = SHAPES[cls]
    mesh = vehicle_mesh(shape)
    np.testing.assert_allclose(mesh.keypoints, shape.keypoints(), atol=1e-12)
    for j, faces in enumerate(mesh.keypoint_faces):
        assert all(_on_face(mesh, mesh.keypoints[j], f, 1e-7) for f in faces), (cls, j)


@pytest.mark.parametrize("cls", sorted(SHAPES))
def test_keypoint_materials(cls):
    """Wheel keypoints sit inside the rim decal, light keypoints inside a light decal."""
    mesh = vehicle_mesh(SHAPES[cls])
    decals = np.nonzero(mesh.parent >= 0)[0]
    for j in range(8):
        want = Material.RIM if j < 4 else (Material.HEADLIGHT if j < 6 else Material.TAILLIGHT)
        hits = [f for f in decals if mesh.material[f] == want
                and _on_face(mesh, mesh.keypoints[j], f, 1e-7)]
        assert hits, (cls, j)


def test_normals_point_outwards():
    mesh = vehicle_mesh(SHAPES["car"])
    centre = np.array([0.0, SHAPES["car"].wheelbase / 2, 0.7])
    hull = (mesh.layer == Layer.HULL) & (mesh.parent < 0)
    pts = mesh.face_points()
    # Every hull face normal points away from the body centre.
    assert np.all(np.sum((pts[hull] - centre) * mesh.normals[hull], axis=1) > 0)
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-12)


def test_scaled_mesh_keeps_keypoints_on_faces():
    s = np.array([1.05, 0.95, 1.02])
    mesh = vehicle_mesh(SHAPES["van"]).scaled(s)
    np.testing.assert_allclose(mesh.keypoints, SHAPES["van"].keypoints() * s)
    for j, faces in enumerate(mesh.keypoint_faces):
        assert all(_on_face(mesh, mesh.keypoints[j], f, 1e-7) for f in faces)
    np.testing.assert_allclose(mesh.tris, vehicle_mesh(SHAPES["van"]).tris * s)


def test_pedestrian_mesh_height():
    m = pedestrian_mesh(1.8)
    assert m.vertices[:, 2].max() == pytest.approx(1.8)
    assert len(m.keypoints) == 0
