import json


from kdfplus_pl.summarize import main, table, trim


def _result(method, seed, mr, f):
    return {"domains": ["a", "b"], "recall_at_1": [[50.0 + seed, None], [40.0, 60.0]], "mean_recall_at_1": mr,
            "forgetting": f, "forgetting_common": f, "method": method, "backbone": "pnv", "seed": seed,
            "config": {"trainer": {"max_epochs": 8}, "data": {"preset": "default", "preprocess": {"num_points": 512}}}}


def test_table_mean_and_std_over_seeds():
    rows = table([trim(_result("kdf_plus", 0, 50.0, 1.0)), trim(_result("kdf_plus", 1, 52.0, 3.0)), trim(_result("finetune", 0, 40.0, 9.0))])
    assert "| kdf_plus | pnv | 2 | 51.00 ± 1.41 | 2.00 ± 1.41 |" in rows
    assert "| finetune | pnv | 1 | 40.00 | 9.00 |" in rows
    assert "50.50 ± 0.71 / 60.00" in rows  # R@1 right after training on each domain


def test_collect_writes_trimmed_copies(tmp_path, capsys):
    src = tmp_path / "results.json"
    src.write_text(json.dumps(_result("kdf", 2, 45.0, 4.0)))
    main([str(src), "--collect", str(tmp_path / "kept")])
    kept = json.loads((tmp_path / "kept" / "kdf-pnv-seed2.json").read_text())
    assert "config" not in kept and kept["settings"]["epochs"] == 8 and kept["mean_recall_at_1"] == 45.0
    assert "| kdf | pnv | 1 | 45.00 |" in capsys.readouterr().out
