"""``GET /api/v1/archive?rsu_id`` (file list with sizes), file downloads, retention.

Downloads take the path apart into validated pieces (rsu_id pattern, a YYYY-MM-DD date, an
hour-file or image name) and then check that the resolved path is inside the archive root,
so no ``..``, absolute path, encoded separator or symlink can reach another file.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse

from server.api.deps import backoffice, check_rsu_id, require_read, require_write
from server.archive import DATE_RE, HOUR_FILE_RE, iter_files

router = APIRouter(tags=["archive"])
IMAGE_RE = re.compile(r"^\d{1,12}\.\d{3}\.jpg$")


@router.get("/archive", dependencies=[Depends(require_read)], summary="Archive files of an RSU")
def list_archive(
    request: Request,
    rsu_id: str = Query(..., description="the RSU"),
    images: bool = Query(False, description="also list every image"),
) -> dict[str, Any]:
    check_rsu_id(rsu_id)
    root = backoffice(request).writer.root
    files = []
    n_images = 0
    for rel, path in iter_files(root, rsu_id):
        is_image = "/images/" in rel
        n_images += is_image
        if is_image and not images:
            continue
        files.append({"path": rel, "bytes": path.stat().st_size})
    return {"rsu_id": rsu_id, "files": files, "images": n_images}


def _safe(root: Path, *parts: str) -> Path:
    base = root.resolve()
    path = base.joinpath(*parts).resolve()
    if base not in path.parents or not path.is_file():
        raise HTTPException(404, "no such archive file")
    return path


def _check(rsu_id: str, date: str) -> None:
    check_rsu_id(rsu_id)
    if not DATE_RE.match(date):
        raise HTTPException(422, f"date {date!r} is not YYYY-MM-DD")


@router.get(
    "/archive/{rsu_id}/{date}/{name}",
    dependencies=[Depends(require_read)],
    summary="Download one hour file (HH.csv, HH.warnings.csv, optionally .gz)",
)
def download(request: Request, rsu_id: str, date: str, name: str) -> FileResponse:
    _check(rsu_id, date)
    if not HOUR_FILE_RE.match(name):
        raise HTTPException(422, f"{name!r} is not an hour file name (HH.csv, HH.warnings.csv)")
    path = _safe(backoffice(request).writer.root, rsu_id, date, name)
    media = "application/gzip" if name.endswith(".gz") else "text/csv"
    return FileResponse(path, media_type=media, filename=name)


@router.get(
    "/archive/{rsu_id}/{date}/images/{name}",
    dependencies=[Depends(require_read)],
    summary="Download one snapshot (<ts>.jpg)",
)
def download_image(request: Request, rsu_id: str, date: str, name: str) -> FileResponse:
    _check(rsu_id, date)
    if not IMAGE_RE.match(name):
        raise HTTPException(422, f"{name!r} is not an image name (<epoch s>.<ms>.jpg)")
    path = _safe(backoffice(request).writer.root, rsu_id, date, "images", name)
    return FileResponse(path, media_type="image/jpeg")


@router.post(
    "/archive/retention",
    dependencies=[Depends(require_write)],
    summary="Apply the retention and disk limits now",
)
def retention(request: Request) -> dict[str, Any]:
    writer = backoffice(request).writer
    deleted = writer.apply_retention()
    return {"deleted": [p.relative_to(writer.root).as_posix() for p in deleted]}
