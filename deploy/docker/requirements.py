"""Write the runtime requirement files of the container images from pyproject.toml.

``python deploy/docker/requirements.py pyproject.toml OUTDIR`` writes

* ``OUTDIR/edge.txt``   — every ``[project].dependencies`` entry except onnxruntime, which
  the edge image installs separately (``onnxruntime`` on amd64/arm64, ``onnxruntime-gpu``
  on a Jetson base; both provide the same ``onnxruntime`` module and must not be installed
  together);
* ``OUTDIR/server.txt`` — only what the back office imports (it never loads the vision
  runtime: DESIGN.md "Dependency direction"), so the server image has no OpenCV,
  onnxruntime, SciPy or pyproj.

The version specifiers are the ones in pyproject.toml, so the images cannot drift from it.
The package itself is then installed with ``pip install --no-deps``.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import tomllib

#: Distributions the edge image installs by itself (chosen by a build argument).
EDGE_SEPARATE = frozenset({"onnxruntime"})
#: Distributions the back office needs at run time (server/ imports + rsu/messages.py).
SERVER_NEEDS = frozenset({"pydantic", "pyyaml", "eclipse-zenoh", "fastapi", "uvicorn", "cbor2"})


def _name(requirement: str) -> str:
    """The normalised distribution name of a PEP 508 requirement string."""
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    if not m:
        raise ValueError(f"cannot read a distribution name from {requirement!r}")
    return re.sub(r"[-_.]+", "-", m.group(1)).lower()


def split(dependencies: list[str]) -> tuple[list[str], list[str]]:
    """(edge, server) requirement lines from ``[project].dependencies``."""
    names = {_name(d) for d in dependencies}
    missing = (SERVER_NEEDS | EDGE_SEPARATE) - names
    if missing:
        raise ValueError(f"pyproject.toml lacks dependencies the images need: {sorted(missing)}")
    edge = [d for d in dependencies if _name(d) not in EDGE_SEPARATE]
    server = [d for d in dependencies if _name(d) in SERVER_NEEDS]
    return edge, server


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: requirements.py PYPROJECT.toml OUTDIR", file=sys.stderr)
        return 2
    project = tomllib.loads(Path(argv[0]).read_text())["project"]
    edge, server = split(list(project["dependencies"]))
    out = Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    (out / "edge.txt").write_text("\n".join(edge) + "\n")
    (out / "server.txt").write_text("\n".join(server) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
