"""rsu: the edge process of a self-calibrating roadside unit."""

from __future__ import annotations

__version__ = "0.1.0"
