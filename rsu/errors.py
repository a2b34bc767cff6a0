"""Exception tree of the edge package.

Every error that a user can cause (bad file, bad config value, bad argument) derives from
:class:`RsuError`; the CLI turns it into a message on stderr and exit code 2.
"""

from __future__ import annotations


class RsuError(Exception):
    """Base class of user-facing errors raised by the ``rsu`` package."""


class InputError(RsuError, ValueError):
    """A file, argument or message that cannot be used; the message names it."""


class ConfigError(RsuError, ValueError):
    """A configuration value that fails validation; the message names the field."""


class ModelError(RsuError):
    """A model file that is missing, corrupt or of the wrong shape."""


class SourceError(RsuError):
    """A video source that cannot be opened or stopped delivering frames."""
