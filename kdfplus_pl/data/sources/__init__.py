"""Data sources by name. Each turns its raw input into the arrays of a domain store.

A source class has ``describe()`` (what determines its output, for the
manifest), ``fingerprint()`` (hash of that, to reuse a matching store),
``max_range`` (metres, for preprocessing; None if the source is already
preprocessed) and ``build(preprocess_cfg) -> dict of arrays``.
"""

from __future__ import annotations

from kdfplus_pl.data.sources.synthetic import SyntheticSource
from kdfplus_pl.errors import ConfigError

SOURCES = {"synthetic": SyntheticSource}


def make_source(kind: str, **kwargs):
    if kind not in SOURCES:
        raise ConfigError(f"domain source kind={kind!r} is unknown. Available: {sorted(SOURCES)}.")
    return SOURCES[kind](**kwargs)
