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


class TrainingDiverged(KdfError):
    """The loss kept coming out NaN or infinite; the message names the loss term(s) and the fix."""


class RunInUse(KdfError):
    """Another process holds the run folder's lock."""


def build_registered(registry: dict, name, kwargs: dict, where: str):
    """``registry[name](**kwargs)``, with a ConfigError naming ``where`` for an unknown name or bad keys."""
    if name not in registry:
        raise ConfigError(f"{where}: {name!r} is unknown. Choose one of {sorted(registry)}.")
    try:
        return registry[name](**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
