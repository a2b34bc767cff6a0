"""The camera model of the project (DESIGN.md "Camera model", a contract).

World→camera ``X_c = R X_w + T``; undistorted offsets ``x_u = f X_c/Z_c``,
``y_u = f Y_c/Z_c``; Tsai radial distortion acts on the *distorted* offsets,
``x_u = x_d (1 + k1 r_d²)`` with ``r_d² = x_d² + y_d²`` in pixels; pixels
``u = cx + sx x_d``, ``v = cy + y_d``. With ``k1 = 0`` and ``sx = 1`` this is the plain pinhole
``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``.

Pose convention: *tilt* is the angle of the optical axis below the horizon (positive looking
down), *roll* the rotation about the optical axis (positive moves points on the right of the
image down), *yaw* the azimuth of the optical axis' horizontal projection, clockwise from
the world +y axis. With ``yaw = 0`` and the camera at ``(0, 0, h)`` the world frame is the
scene frame of DESIGN.md. All angles are radians here; degrees appear only at the CLI/JSON
boundary.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]

#: Newton iterations used to invert the distortion polynomial; it converges monotonically
#: (see :func:`distort_offsets`) and reaches 1e-9 px in 3-5 steps for realistic lenses.
_NEWTON_STEPS = 30
_MIN_DEPTH = 1e-9


def as_points(a: ArrayLike, dim: int, name: str) -> FloatArray:
    """``a`` as an (N, dim) float array (a single point becomes (1, dim)); a wrong shape
    raises CalibrationError naming ``name``."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise CalibrationError(f"{name}: expected shape (N, {dim}), got {arr.shape}")
    return arr


def rot_z(angle: float) -> FloatArray:
    """Rotation by ``angle`` (rad) about z: ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _tilt_matrix(tilt: float) -> FloatArray:
    """Scene→camera rotation of a camera tilted ``tilt`` (rad) below the horizon, no roll."""
    c, s = np.cos(tilt), np.sin(tilt)
    return np.array([[1.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s]])


def _yaw_matrix(yaw: float) -> FloatArray:
    """World→scene rotation: rows are the scene x/y/z axes for an optical axis at ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_pose(tilt: float, roll: float, yaw: float = 0.0) -> FloatArray:
    """World→camera rotation ``R = Rz(roll) · M(tilt) · A(yaw)`` (angles in radians)."""
    return rot_z(roll) @ _tilt_matrix(tilt) @ _yaw_matrix(yaw)


def pose_angles_from_rotation(R: ArrayLike) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_from_pose`: ``(tilt, roll, yaw)`` in radians.

    ``R``'s third row is the optical axis in the world frame,
    ``(cos t sin yaw, cos t cos yaw, -sin t)``; roll follows from ``R A(yaw)ᵀ M(t)ᵀ``.
    Yaw is undefined for a camera looking straight down (tilt = 90°); 0 is returned then.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise CalibrationError(f"R: expected shape (3, 3), got {R.shape}")
    axis = R[2]
    tilt = float(np.arcsin(np.clip(-axis[2], -1.0, 1.0)))
    horiz = np.hypot(axis[0], axis[1])
    yaw = float(np.arctan2(axis[0], axis[1])) if horiz > 1e-12 else 0.0
    rz = R @ _yaw_matrix(yaw).T @ _tilt_matrix(tilt).T
    roll = float(np.arctan2(rz[1, 0], rz[0, 0]))
    return tilt, roll, yaw


def orthonormalize(R: ArrayLike) -> FloatArray:
    """Nearest rotation matrix to ``R`` in the Frobenius sense (SVD projection, det = +1)."""
    u, _, vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def distort_offsets(xu: ArrayLike, k1: float) -> FloatArray:
    """Distorted offsets ``x_d`` (N, 2) px from undistorted ``x_u`` (N, 2) px.

    Solves ``r_u = r_d (1 + k1 r_d²)`` for ``r_d`` by Newton's method started at ``r_u``.
    The cubic is convex (k1 > 0) or concave (k1 < 0) on r > 0, so the iteration approaches
    the root monotonically. For k1 < 0 radii beyond the polynomial's maximum,
    ``r_u > 2 / (3 sqrt(-3 k1))``, have no preimage and give NaN.
    """
    xu = np.asarray(xu, dtype=np.float64)
    if k1 == 0.0:
        return xu.copy()
    ru = np.hypot(xu[..., 0], xu[..., 1])
    rd = ru.copy()
    for _ in range(_NEWTON_STEPS):
        g = k1 * rd**3 + rd - ru
        dg = 3.0 * k1 * rd**2 + 1.0
        step = g / np.where(np.abs(dg) > 1e-12, dg, np.nan)
        rd = rd - step
        if np.all(~np.isfinite(step) | (np.abs(step) < 1e-10)):
            break
    if k1 < 0:
        rd = np.where(ru > 2.0 / (3.0 * np.sqrt(-3.0 * k1)), np.nan, rd)
    scale = np.where(ru > 0, rd / np.where(ru > 0, ru, 1.0), 1.0)
    return xu * scale[..., None]


def undistort_offsets(xd: ArrayLike, k1: float) -> FloatArray:
    """Undistorted offsets (N, 2) px from distorted ``x_d``: ``x_u = x_d (1 + k1 r_d²)``."""
    xd = np.asarray(xd, dtype=np.float64)
    r2 = np.sum(xd**2, axis=-1, keepdims=True)
    return xd * (1.0 + k1 * r2)


class CameraPose(NamedTuple):
    """Camera position (m) and orientation (rad) in the world frame."""

    x: float
    y: float
    height: float
    tilt: float
    roll: float
    yaw: float


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: intrinsics, Tsai k1 and sx, and the world→camera pose.

    Attributes:
        f: focal length, px.
        cx, cy: principal point, px.
        R: (3, 3) world→camera rotation.
        T: (3,) world→camera translation, world units (metres in the scene frame).
        k1: Tsai radial distortion on distorted offsets, 1/px².
        sx: horizontal scale factor (pixel aspect).
        image_size: (W, H) px, when known.
    """

    f: float
    cx: float
    cy: float
    R: FloatArray
    T: FloatArray
    k1: float = 0.0
    sx: float = 1.0
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=np.float64)
        T = np.array(self.T, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3):
            raise CalibrationError(f"R: expected shape (3, 3), got {R.shape}")
        if T.shape != (3,):
            raise CalibrationError(f"T: expected shape (3,), got {T.shape}")
        scalars = {"f": self.f, "cx": self.cx, "cy": self.cy, "k1": self.k1, "sx": self.sx}
        for name, value in scalars.items():
            if not np.isfinite(value):
                raise CalibrationError(f"{name}: must be finite, got {value}")
        if not np.all(np.isfinite(R)) or not np.all(np.isfinite(T)):
            raise CalibrationError("R and T must be finite")
        if self.f <= 0:
            raise CalibrationError(f"f: must be positive, got {self.f}")
        if self.sx <= 0:
            raise CalibrationError(f"sx: must be positive, got {self.sx}")
        R.setflags(write=False)
        T.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "f", float(self.f))
        if self.image_size is not None:
            w, h = (int(v) for v in self.image_size)
            object.__setattr__(self, "image_size", (w, h))

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_pose(
        cls,
        f: float,
        height: float,
        tilt: float,
        roll: float = 0.0,
        yaw: float = 0.0,
        *,
        x: float = 0.0,
        y: float = 0.0,
        cx: float,
        cy: float,
        k1: float = 0.0,
        sx: float = 1.0,
        image_size: tuple[int, int] | None = None,
    ) -> Camera:
        """Camera at ``(x, y, height)`` with the given tilt/roll/yaw (radians)."""
        R = rotation_from_pose(tilt, roll, yaw)
        T = -R @ np.array([x, y, height], dtype=np.float64)
        return cls(f=f, cx=cx, cy=cy, R=R, T=T, k1=k1, sx=sx, image_size=image_size)

    def replace(self, **changes: Any) -> Camera:
        """A copy with some fields changed (cameras are immutable)."""
        return dataclasses.replace(self, **changes)

    # --- derived quantities -------------------------------------------------------------
    @property
    def center(self) -> FloatArray:
        """(3,) camera centre in the world frame, ``-Rᵀ T``."""
        return -self.R.T @ self.T

    @property
    def K(self) -> FloatArray:
        """(3, 3) pinhole intrinsics ``[[sx f, 0, cx], [0, f, cy], [0, 0, 1]]`` (no k1)."""
        return np.array([[self.sx * self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0, 0, 1.0]])

    def pose(self) -> CameraPose:
        """Position and (tilt, roll, yaw) of the camera in the world frame."""
        c = self.center
        tilt, roll, yaw = pose_angles_from_rotation(self.R)
        return CameraPose(float(c[0]), float(c[1]), float(c[2]), tilt, roll, yaw)

    def ground_homography(self) -> FloatArray:
        """(3, 3) ``H`` mapping ground points ``(X, Y, 1)`` on Z = 0 to undistorted pixels."""
        return self.K @ np.column_stack([self.R[:, 0], self.R[:, 1], self.T])

    # --- projection ---------------------------------------------------------------------
    def world_to_camera(self, points_w: ArrayLike) -> FloatArray:
        """(N, 3) world points → (N, 3) camera coordinates."""
        pw = as_points(points_w, 3, "points_w")
        return pw @ self.R.T + self.T

    def project(self, points_w: ArrayLike) -> FloatArray:
        """(N, 3) world points → (N, 2) distorted pixels; NaN rows at or behind the camera."""
        pc = self.world_to_camera(points_w)
        z = pc[:, 2]
        front = z > _MIN_DEPTH
        zs = np.where(front, z, 1.0)
        xu = self.f * pc[:, :2] / zs[:, None]
        xd = distort_offsets(xu, self.k1)
        uv = np.column_stack([self.cx + self.sx * xd[:, 0], self.cy + xd[:, 1]])
        uv[~front] = np.nan
        return uv

    def _undistorted_offsets(self, uv: ArrayLike) -> FloatArray:
        uv = as_points(uv, 2, "pixels")
        xd = np.column_stack([(uv[:, 0] - self.cx) / self.sx, uv[:, 1] - self.cy])
        return undistort_offsets(xd, self.k1)

    def undistort_pixels(self, uv: ArrayLike) -> FloatArray:
        """(N, 2) pixels → (N, 2) pixels that the same camera with k1 = 0 would see."""
        xu = self._undistorted_offsets(uv)
        return np.column_stack([self.cx + self.sx * xu[:, 0], self.cy + xu[:, 1]])

    def distort_pixels(self, uv_undistorted: ArrayLike) -> FloatArray:
        """Inverse of :meth:`undistort_pixels`."""
        uv = as_points(uv_undistorted, 2, "pixels")
        xu = np.column_stack([(uv[:, 0] - self.cx) / self.sx, uv[:, 1] - self.cy])
        xd = distort_offsets(xu, self.k1)
        return np.column_stack([self.cx + self.sx * xd[:, 0], self.cy + xd[:, 1]])

    def rays(self, uv: ArrayLike) -> FloatArray:
        """(N, 2) pixels → (N, 3) unit ray directions in the world frame (from ``center``)."""
        xu = self._undistorted_offsets(uv)
        d_cam = np.column_stack([xu / self.f, np.ones(len(xu))])
        d_w = d_cam @ self.R  # Rᵀ d for each row
        return d_w / np.linalg.norm(d_w, axis=1, keepdims=True)

    def intersect_plane(self, uv: ArrayLike, z: ArrayLike = 0.0) -> FloatArray:
        """(N, 2) pixels → (N, 3) world points where the rays meet the plane Z = ``z`` (one
        height, or (N,) heights, one per pixel).

        Rows are NaN where the ray is parallel to the plane or meets it behind the camera
        (pixels above the horizon for the ground plane).
        """
        d = self.rays(uv)
        c = self.center
        dz = d[:, 2]
        ok = np.abs(dz) > 1e-12
        s = np.where(ok, (np.asarray(z, dtype=np.float64) - c[2]) / np.where(ok, dz, 1.0),
                     np.nan)
        s = np.where(s > 0, s, np.nan)
        return c + s[:, None] * d

    # --- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict: f, cx, cy, k1, sx, R (3×3 lists), T, image_size."""
        return {
            "f": self.f,
            "cx": float(self.cx),
            "cy": float(self.cy),
            "k1": float(self.k1),
            "sx": float(self.sx),
            "R": self.R.tolist(),
            "T": self.T.tolist(),
            "image_size": list(self.image_size) if self.image_size else None,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        """Inverse of :meth:`to_dict`; a missing or malformed field raises CalibrationError."""
        try:
            size = d.get("image_size")
            return cls(
                f=float(d["f"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                R=np.asarray(d["R"], dtype=np.float64),
                T=np.asarray(d["T"], dtype=np.float64),
                k1=float(d.get("k1", 0.0)),
                sx=float(d.get("sx", 1.0)),
                image_size=tuple(size) if size else None,
            )
        except KeyError as exc:
            raise CalibrationError(f"camera: missing field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"camera: malformed field: {exc}") from exc
