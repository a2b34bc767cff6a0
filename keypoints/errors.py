"""Exception tree of the keypoint package.

``keypoints`` sits below ``rsu`` in the dependency direction (DESIGN.md), so it has its own
small tree; ``rsu.cli.keypoints`` maps it onto :mod:`rsu.errors` for the command line.
"""

from __future__ import annotations


class KeypointError(Exception):
    """Base class of user-facing errors raised by the ``keypoints`` package."""


class ModelError(KeypointError):
    """A model file that is missing, corrupt or of the wrong shape; the message names it."""


class LabelError(KeypointError, ValueError):
    """A training/evaluation label file or input array that cannot be used."""
