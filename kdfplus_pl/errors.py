"""Exception types raised by kdfplus_pl.

Every error is meant to be read by a user who has to fix something, so the
messages name the offending file or config key and say what to do about it.
"""

from __future__ import annotations


class KdfError(Exception):
    """Base class of all errors raised on purpose by kdfplus_pl."""


class DataError(KdfError):
    """A bad data file or folder: missing, unreadable, truncated, wrong shape,
    non-finite values, or too few usable points. The message names the file
    (or scan) and the fix."""


class ConfigError(KdfError):
    """A config value outside its allowed range. The message names the key,
    the value, the allowed range and the fix."""
