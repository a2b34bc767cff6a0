"""``rsu calibrate points INPUT.json``: Tsai calibration from known 3-D points.

INPUT (DESIGN.md "CLI", a contract)::

    {"world": [[X, Y, Z], ...], "image": [[u, v], ...], "image_size": [W, H],
     "principal_point": [cx, cy]}            # principal_point optional: image centre

Output (``--json``): ``{"f_px", "sx", "k1", "cx", "cy", "R" (3×3), "T" (3),
"camera_center" (3), "reprojection_rmse_px", "n_points"}`` plus the optional fields
``"sse_px2"`` (sum of squared distorted-pixel errors), ``"coplanar"`` and ``"estimated"``
(the refined parameters). Non-coplanar points use the 7-unknown Tsai solve, coplanar ones
(all Z equal) the 5-unknown one; both are followed by full nonlinear refinement.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from rsu.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "points",
        help="Tsai calibration from world points and their pixels",
        description=(
            "Calibrate a camera from >= 7 non-coplanar or >= 5 coplanar (all Z equal) points "
            "with known world coordinates and pixels: Tsai's linear solve, then nonlinear "
            "refinement of f, R, T (and sx for non-coplanar points)."
        ),
    )
    p.add_argument("input", type=Path, metavar="INPUT.json", help="world/image correspondences")
    p.add_argument(
        "--estimate-principal-point",
        action="store_true",
        help="refine cx, cy (default: held at principal_point or the image centre)",
    )
    p.add_argument(
        "--estimate-distortion", action="store_true", help="refine Tsai's radial k1 (1/px²)"
    )
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(func=cmd_points)


def _number_rows(doc: dict[str, Any], key: str, dim: int, path: Path) -> list[list[float]]:
    rows = doc[key]
    if not isinstance(rows, list) or not rows:
        raise InputError(f"{path}: {key!r} must be a non-empty list of [{dim} numbers] rows")
    for n, row in enumerate(rows):
        ok = isinstance(row, list) and len(row) == dim
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in row)
        if not ok:
            raise InputError(f"{path}: {key!r} row {n} must be {dim} numbers, got {row!r}")
    return rows


def _pair(doc: dict[str, Any], key: str, path: Path) -> list[float] | None:
    value = doc.get(key)
    if value is None:
        return None
    ok = isinstance(value, list) and len(value) == 2
    ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    if not ok or not all(math.isfinite(v) for v in value):
        raise InputError(f"{path}: {key!r} must be two numbers, got {value!r}")
    return value


def load_input(path: Path) -> dict[str, Any]:
    """Read and check INPUT.json; the errors name the file and the bad key."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{path}: no such file") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object with 'world' and 'image'")
    for key in ("world", "image"):
        if key not in doc:
            raise InputError(f"{path}: missing key {key!r}")
    world = _number_rows(doc, "world", 3, path)
    image = _number_rows(doc, "image", 2, path)
    if len(world) != len(image):
        raise InputError(
            f"{path}: 'world' and 'image' have different lengths ({len(world)} vs {len(image)})"
        )
    size = _pair(doc, "image_size", path)
    if size is not None and (any(v <= 0 for v in size) or any(v != int(v) for v in size)):
        raise InputError(f"{path}: 'image_size' must be two positive integers, got {size!r}")
    pp = _pair(doc, "principal_point", path)
    if size is None and pp is None:
        raise InputError(f"{path}: missing key 'image_size' (or give 'principal_point')")
    return {
        "world": world,
        "image": image,
        "image_size": None if size is None else (int(size[0]), int(size[1])),
        "principal_point": pp,
    }


def cmd_points(args: argparse.Namespace) -> int:
    from calibration.errors import CalibrationError
    from calibration.tsai import calibrate_points

    data = load_input(args.input)
    try:
        result = calibrate_points(
            data["world"],
            data["image"],
            data["image_size"],
            data["principal_point"],
            estimate_principal_point=args.estimate_principal_point,
            estimate_distortion=args.estimate_distortion,
        )
    except CalibrationError as exc:
        raise InputError(f"{args.input}: {exc}") from exc
    cam = result.camera
    doc = {
        "f_px": cam.f,
        "sx": float(cam.sx),
        "k1": float(cam.k1),
        "cx": float(cam.cx),
        "cy": float(cam.cy),
        "R": cam.R.tolist(),
        "T": cam.T.tolist(),
        "camera_center": cam.center.tolist(),
        "reprojection_rmse_px": result.rmse_px,
        "n_points": result.n_points,
        "sse_px2": result.sse_px2,
        "coplanar": result.coplanar,
        "estimated": list(result.estimated),
    }
    if args.json:
        from rsu.cli.main import emit_json

        emit_json(doc)
    else:
        print(_format(doc))
    return 0


def _format(doc: dict[str, Any]) -> str:
    def vec(v: list[float]) -> str:
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    kind = "coplanar (5-unknown)" if doc["coplanar"] else "non-coplanar (7-unknown)"
    lines = [
        f"Tsai calibration, {doc['n_points']} points, {kind} solve + refinement of "
        f"{', '.join(doc['estimated']) or 'nothing'}",
        f"  f        {doc['f_px']:.4f} px",
        f"  sx       {doc['sx']:.6f}",
        f"  k1       {doc['k1']:.6g} 1/px²",
        f"  cx, cy   {doc['cx']:.3f}, {doc['cy']:.3f} px",
        "  R        " + "\n           ".join(vec(row) for row in doc["R"]),
        f"  T        {vec(doc['T'])}",
        f"  centre   {vec(doc['camera_center'])}",
        f"  rmse     {doc['reprojection_rmse_px']:.6f} px",
        f"  sse      {doc['sse_px2']:.6f} px²",
    ]
    return "\n".join(lines)
