"""``rsu calibrate vehicles INPUT.jsonl``: self-calibration from vehicle keypoints.

INPUT (DESIGN.md "CLI", a contract): one JSON object per line,
``{"t": seconds, "track_id": int, "class": "car", "keypoints": [[u, v, score] ×12]}``
(score 0 = not visible). The principal point is the image centre unless
``--principal-point CX CY`` is given.

Output (``--json``): ``{"f_px", "camera_height_m", "tilt_deg", "roll_deg", "R", "T",
"n_vehicles", "n_observations", "reprojection_rmse_px", "uncertainty": {...},
"history": [{"n_vehicles", "f_px", "camera_height_m", "tilt_deg", "roll_deg"}, ...]}``
with R, T in the scene frame (camera above the origin, y along the optical axis' ground
projection), plus the optional fields ``"k1"``, ``"cx"``, ``"cy"``, ``"calib_version"``
(camera versions published while reading) and ``"converged"``.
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
        "vehicles",
        help="self-calibration from the keypoints of passing vehicles",
        description=(
            "Estimate focal length, camera height, tilt and roll from vehicle keypoints "
            "(one JSON object per line) by a joint robust fit against the class templates."
        ),
    )
    p.add_argument("input", type=Path, metavar="INPUT.jsonl", help="keypoint observations")
    p.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        required=True,
        metavar=("W", "H"),
        help="image width and height, px",
    )
    p.add_argument(
        "--template",
        type=Path,
        metavar="FILE.json",
        help="vehicle templates (DESIGN.md format; default: the built-in classes)",
    )
    p.add_argument(
        "--principal-point",
        type=float,
        nargs=2,
        metavar=("CX", "CY"),
        help="principal point, px (default: the image centre)",
    )
    p.add_argument(
        "--estimate-distortion", action="store_true", help="also estimate Tsai's radial k1"
    )
    p.add_argument(
        "--noise-px",
        type=float,
        default=1.5,
        help="expected keypoint noise, px (default 1.5)",
    )
    p.add_argument(
        "--refine-every",
        type=int,
        default=10,
        metavar="N",
        help="refine (and add a history entry) every N new vehicles (default 10)",
    )
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(func=cmd_vehicles)


def read_observations(path: Path) -> list[Any]:
    """Parse the JSONL file; a bad line raises InputError naming its line number."""
    from calibration.errors import CalibrationError
    from calibration.selfcal import VehicleObservation

    try:
        text = path.read_text()
    except FileNotFoundError as exc:
        raise InputError(f"{path}: file not found") from exc
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc}") from exc
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path} line {n}: invalid JSON: {exc.msg}") from exc
        try:
            out.append(VehicleObservation.from_json(doc))
        except CalibrationError as exc:
            raise InputError(f"{path} line {n}: {exc}") from exc
    if not out:
        raise InputError(f"{path}: no observations")
    return out


def calibrate(
    observations: list[Any],
    image_size: tuple[int, int],
    principal_point: tuple[float, float] | None = None,
    templates: dict[str, Any] | None = None,
    *,
    estimate_distortion: bool = False,
    noise_px: float = 1.5,
    refine_every: int = 10,
    source: str = "input",
) -> dict[str, Any]:
    """Feed the observations in order, refining every ``refine_every`` new vehicles;
    returns the contract's output document."""
    from calibration.errors import CalibrationError
    from calibration.selfcal import SelfCalConfig, SelfCalibrator

    config = SelfCalConfig(estimate_k1=estimate_distortion, sigma_px=noise_px)
    cal = SelfCalibrator(image_size, principal_point, templates, config)
    tracks: set[int] = set()
    next_refine = max(config.bootstrap_vehicles, 1)
    for n, obs in enumerate(observations, start=1):
        try:
            kept = cal.update(obs)
        except CalibrationError as exc:
            raise InputError(f"{source} observation {n} (track {obs.track_id}): {exc}") from exc
        if kept and obs.track_id not in tracks:
            tracks.add(obs.track_id)
            if len(tracks) >= next_refine:
                cal.refine()
                next_refine = len(tracks) + refine_every
    est = cal.estimate()
    if est is None:
        raise InputError(
            f"{source}: could not calibrate from {len(tracks)} usable vehicles "
            f"(need at least {config.bootstrap_vehicles} with {config.min_visible}+ "
            "visible keypoints, seen by one camera)"
        )
    doc = est.to_json()
    doc["converged"] = est.converged
    doc["calib_version"] = cal.version
    doc["history"] = cal.history
    return doc


def cmd_vehicles(args: argparse.Namespace) -> int:
    from calibration.errors import CalibrationError
    from calibration.templates import load_templates
    from rsu.cli.main import emit_json

    w, h = args.image_size
    if w <= 0 or h <= 0:
        raise InputError(f"--image-size: must be positive, got {w} {h}")
    if args.refine_every < 1:
        raise InputError(f"--refine-every: must be >= 1, got {args.refine_every}")
    if not (math.isfinite(args.noise_px) and args.noise_px > 0):
        raise InputError(f"--noise-px: must be a positive number, got {args.noise_px}")
    pp = None
    if args.principal_point is not None:
        cx, cy = args.principal_point
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise InputError(f"--principal-point: must be finite, got {cx} {cy}")
        pp = (cx, cy)
    templates = None
    if args.template is not None:
        try:
            templates = load_templates(args.template)
        except CalibrationError as exc:
            raise InputError(f"--template: {exc}") from exc
    observations = read_observations(args.input)
    doc = calibrate(
        observations,
        (w, h),
        pp,
        templates,
        estimate_distortion=args.estimate_distortion,
        noise_px=args.noise_px,
        refine_every=args.refine_every,
        source=str(args.input),
    )
    if args.json:
        emit_json(doc)
    else:
        unc = doc["uncertainty"]
        print(f"f          {doc['f_px']:10.2f} px  ± {unc['f_px']:.2f}")
        print(f"height     {doc['camera_height_m']:10.3f} m   ± {unc['camera_height_m']:.3f}")
        print(f"tilt       {doc['tilt_deg']:10.3f} deg ± {unc['tilt_deg']:.3f}")
        print(f"roll       {doc['roll_deg']:10.3f} deg ± {unc['roll_deg']:.3f}")
        print(f"vehicles   {doc['n_vehicles']:10d}  observations {doc['n_observations']}")
        print(f"rmse       {doc['reprojection_rmse_px']:10.2f} px  converged {doc['converged']}")
    return 0
