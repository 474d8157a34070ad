import numpy as np
import pytest

from kdfplus_pl.data.preprocess import PreprocessConfig
from kdfplus_pl.data.sources.synthetic import SyntheticSource
from kdfplus_pl.errors import ConfigError

PRE = PreprocessConfig(num_points=128, max_range=30.0)


@pytest.fixture(scope="module")
def built():
    src = SyntheticSource("urban_blocks", "sick", preset="tiny", seed=5, scans_per_traversal=20, route_length=200.0)
    return src, src.build(PRE)


def test_generator_is_deterministic(built):
    src, a = built
    b = SyntheticSource("urban_blocks", "sick", preset="tiny", seed=5, scans_per_traversal=20, route_length=200.0).build(PRE)
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    c = SyntheticSource("urban_blocks", "sick", preset="tiny", seed=6, scans_per_traversal=20, route_length=200.0).build(PRE)
    assert not np.array_equal(a["clouds"], c["clouds"])


def test_clouds_are_preprocessed(built):
    _, a = built
    assert a["clouds"].shape == (60, 128, 3) and a["clouds"].dtype == np.float32
    assert np.abs(a["clouds"]).max() <= 1.0 + 1e-6


def test_test_regions_hold_no_training_scans_and_are_revisited(built):
    _, a = built
    train, query = a["train_mask"], a["query_mask"]
    assert query.any() and train.any() and not (train & query).any()
    pos, runs = a["positions"], a["runs"]
    # Every query has a true match (within 25 m) in some other traversal: places are revisited.
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    other_run = runs[:, None] != runs[None]
    assert ((d <= 25) & other_run)[query].any(axis=1).all()


def test_positives_exist_across_traversals(built):
    _, a = built
    pos, runs = a["positions"], a["runs"]
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    cross = (d <= 10) & (runs[:, None] != runs[None])
    assert cross[a["train_mask"]].any(axis=1).mean() > 0.8


def test_revisits_are_not_copies(built):
    """Scans of the same place on another traversal differ (offsets, heading, scene changes)."""
    _, a = built
    pos, runs, clouds = a["positions"], a["runs"], a["clouds"]
    i = 0
    j = int(np.argmin(np.where(runs != runs[i], np.linalg.norm(pos - pos[i], axis=1), np.inf)))
    assert not np.allclose(clouds[i], clouds[j], atol=1e-2)


def test_unknown_names_are_config_errors():
    with pytest.raises(ConfigError, match="world='moon'"):
        SyntheticSource("moon", "sick")
    with pytest.raises(ConfigError, match="traversals must be >= 2"):
        SyntheticSource("campus", "sick", traversals=1)
