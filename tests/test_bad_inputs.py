"""More bad inputs, each with the message a user reads (the rest live beside their modules'
tests: test_config.py, test_scans.py, test_preprocess.py, test_store.py, test_real_sources.py,
test_reliability.py; docs/reliability.md lists them all)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kdfplus_pl.data.store import FORMAT_VERSION, DomainStore, Thresholds
from kdfplus_pl.errors import ConfigError, DataError
from kdfplus_pl.protocol import run


@pytest.mark.parametrize(
    "override,match",
    [
        ("method=kdf_plus method.memory.num_pairs=0", r"memory.num_pairs=0 must be >= 1 \(paper: 256 pairs"),
        (
            "method=kdf_plus method.memory.num_pairs=100000",
            r"memory share is \d+ pairs\. Fix: lower method.memory.num_pairs",
        ),
        ("method=kdf_plus method.memory.num_pairs=2", r"num_pairs=2 is smaller than the number of domains \(4\)"),
        ("checkpoint.every_n_train_steps=0", r"checkpoint.every_n_train_steps=0 must be null .* or an integer >= 1"),
        ("data.preprocess.num_points=0", r"data.preprocess.num_points=0: a backbone needs at least 16 points"),
        ("protocol.mode=joint method=kdf_plus", r"protocol.mode=joint .* use method=finetune"),
        ("log_every_n_steps=0", r"log_every_n_steps=0 must be an integer >= 1"),
    ],
)
def test_bad_settings_fail_before_training(compose_cfg, tiny_stores, tmp_path, override, match):
    with pytest.raises(ConfigError, match=match):
        run(compose_cfg(f"output.root={tmp_path}", *override.split()))
    assert not list(tmp_path.rglob("*.ckpt"))


def _toy(tmp_path, **kw):
    n = 40
    pos = np.stack([np.arange(n) % 20 * 4.0, np.zeros(n)], 1)
    args = {
        "name": "toy",
        "clouds": np.zeros((n, 8, 3), np.float32),
        "positions": pos,
        "runs": np.repeat([0, 1], 20),
        "timestamps": np.arange(n, dtype=float),
        "train_mask": np.ones(n, bool),
        "eval_mask": np.ones(n, bool),
        "query_mask": np.ones(n, bool),
        "thresholds": Thresholds(10, 20, 10),
        "source": {},
        "preprocess": {},
        "fingerprint": "f",
    }
    args.update(kw)
    return DomainStore.write(tmp_path / "toy", **args)


def test_empty_evaluation_set_is_named(tmp_path):
    with pytest.raises(DataError, match=r"evaluation set 'all' is empty\. Fix: check the test runs"):
        _toy(tmp_path, eval_mask=np.zeros(40, bool))
    assert not (tmp_path / "toy").exists()  # nothing that looks like a store is left


def test_query_set_without_true_matches_is_named(tmp_path):
    with pytest.raises(DataError, match=r"no query has a true match"):
        _toy(tmp_path, evaluation={"kind": "single_session", "exclusion_s": 1e6})


def test_single_session_truth_count_is_the_metrics_revisit_count(tmp_path):
    """The store's check counts exactly the revisits the metric scores (same database, radius, float64)."""
    from kdfplus_pl.metrics import single_session_recall

    rng = np.random.default_rng(3)
    n = 300
    pos = np.cumsum(rng.normal(0, 3, (n, 2)), 0) % 60.0  # a wrapped walk: many revisits, many not
    ts = np.sort(rng.integers(0, 200, n)).astype(float)  # tied timestamps on purpose
    store = _toy(
        tmp_path,
        clouds=np.zeros((n, 8, 3), np.float32),
        positions=pos,
        runs=np.zeros(n, int),
        timestamps=ts,
        train_mask=np.ones(n, bool),
        eval_mask=np.ones(n, bool),
        query_mask=np.ones(n, bool),
        evaluation={"kind": "single_session", "exclusion_s": 30.0},
    )
    scored = single_session_recall(rng.normal(size=(n, 4)).astype(np.float32), pos, ts, threshold=10, exclusion_s=30.0)
    assert 0 < scored["num_queries"] < n
    assert store.eval_truth_count(0) == scored["num_queries"]


def test_runs_that_never_meet_are_named(tmp_path):
    """Multi-session: two runs 1 km apart give no cross-run match, so Recall@1 would be NaN."""
    pos = np.stack([np.arange(40) % 20 * 4.0 + np.repeat([0.0, 1000.0], 20), np.zeros(40)], 1)
    with pytest.raises(
        DataError,
        match=r"evaluation set 'all': no query has a true match \(a cloud of another run "
        r"within 10 m\).*NaN",
    ):
        _toy(tmp_path, positions=pos)
    near = pos.copy()
    near[20, 0] = 0.0  # one cloud of run 1 revisits run 0's start: the set can be scored
    assert _toy(tmp_path, positions=near).multi_session_truth_count(0) == 4  # 0, 4 and 8 m of run 0, and the revisit


def test_domain_without_training_clouds_is_named(tmp_path):
    with pytest.raises(DataError, match=r"has no training clouds\. Fix: check the source folder and the test regions"):
        _toy(tmp_path, train_mask=np.zeros(40, bool))


def test_store_of_an_older_format_says_to_rebuild(tmp_path):
    store = _toy(tmp_path)
    manifest = json.loads((store.root / "manifest.json").read_text())
    manifest["format_version"] = 1
    (store.root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        DataError, match=rf"format version 1, this package reads version {FORMAT_VERSION}\. Fix: delete .* prepare"
    ):
        DomainStore.open(store.root)


def test_unknown_evaluation_protocol_is_named(tmp_path):
    with pytest.raises(DataError, match=r"evaluation kind 'cross' is not one of"):
        _toy(tmp_path, evaluation={"kind": "cross"})


@pytest.mark.parametrize(
    "override,match",
    [
        ("method=kdf_plus method.sampling=bogus", r"sampling"),
        (
            "backbone=minkloc3d_small +backbone.model.bogus=1",
            r"backbone.model \(backbone=minkloc3d_small\).*bogus.*conf/backbone/minkloc3d_small.yaml",
        ),
    ],
)
def test_method_and_backbone_typos_fail_before_any_data_is_prepared(compose_cfg, tmp_path, override, match, capsys):
    """On real data preparing the domains takes hours: a typo in the method or backbone must not wait for it."""
    with pytest.raises(ConfigError, match=match):
        run(compose_cfg(f"output.root={tmp_path / 'out'}", f"data.root={tmp_path / 'data'}", *override.split()))
    assert "preparing domain" not in capsys.readouterr().out
    assert not (tmp_path / "out").exists()  # no run folder left behind
    assert not (tmp_path / "data").exists() or not any((tmp_path / "data").rglob("*.npy"))


def test_gpu_trainer_without_a_gpu_fails_before_any_data_is_prepared(compose_cfg, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(
        ConfigError,
        match=r"trainer.accelerator=gpu, but this torch .* sees no CUDA GPU\. Fix: run on "
        r"a GPU node .*docs/cluster.md",
    ):
        # (the tiny preset's CPU trainer, with the GPU preset's accelerator; one short step if the check were gone)
        run(
            compose_cfg(
                "trainer.accelerator=gpu",
                "protocol.stop_after=1",
                f"data.root={tmp_path / 'data'}",
                f"output.root={tmp_path / 'out'}",
            )
        )
    assert not (tmp_path / "data").exists() and not (tmp_path / "out").exists()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ConfigError, match=r"trainer.devices=4, but only 1 CUDA GPU\(s\) are visible"):
        run(
            compose_cfg(
                "trainer.accelerator=gpu",
                "trainer.devices=4",
                "protocol.stop_after=1",
                f"output.root={tmp_path / 'out'}",
            )
        )


def test_wandb_logger_without_wandb_installed_names_the_extra(compose_cfg, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    with pytest.raises(ConfigError, match=r'logger=wandb needs wandb .*pip install -e "\.\[wandb\]"'):
        run(compose_cfg("logger=wandb", f"output.root={tmp_path / 'out'}"))
    assert not (tmp_path / "out").exists()
