import json

import pytest

from kdfplus_pl.summarize import main, table, trim


def _result(method, seed, mr, f):
    return {
        "domains": ["a", "b"],
        "recall_at_1": [[50.0 + seed, None], [40.0, 60.0]],
        "mean_recall_at_1": mr,
        "forgetting": f,
        "forgetting_common": f,
        "method": method,
        "backbone": "pnv",
        "seed": seed,
        "config": {"trainer": {"max_epochs": 8}, "data": {"preset": "default", "preprocess": {"num_points": 512}}},
    }


def test_table_mean_and_std_over_seeds():
    rows = table(
        [
            trim(_result("kdf_plus", 0, 50.0, 1.0)),
            trim(_result("kdf_plus", 1, 52.0, 3.0)),
            trim(_result("finetune", 0, 40.0, 9.0)),
        ]
    )
    assert "| kdf_plus | pnv | 2 | 51.00 ± 1.41 | 2.00 ± 1.41 |" in rows
    assert "| finetune | pnv | 1 | 40.00 | 9.00 |" in rows
    assert "50.50 ± 0.71 / 60.00" in rows  # R@1 right after training on each domain


def test_collect_writes_trimmed_copies(tmp_path, capsys):
    src = tmp_path / "results.json"
    machine = {"cpu": "AMD EPYC", "torch_threads": 1, "torch": "2.13.0+cpu", "python": "3.11.7", "cuda_device": None}
    src.write_text(json.dumps({**_result("kdf", 2, 45.0, 4.0), "machine": machine}))
    main([str(src), "--collect", str(tmp_path / "kept")])
    kept = json.loads((tmp_path / "kept" / "kdf-pnv-seed2.json").read_text())
    assert "config" not in kept and kept["settings"]["epochs"] == 8 and kept["mean_recall_at_1"] == 45.0
    assert kept["machine"] == machine  # which CPU and thread count trained it
    assert "| kdf | pnv | 1 | 45.00 |" in capsys.readouterr().out


def test_tag_keeps_variants_of_one_preset_apart(tmp_path, capsys):
    files = []
    for w in (0.01, 0.5):
        r = _result("kdf_plus", 0, 50.0 + 10 * w, 1.0)
        r["config"]["method"] = {"rehearsal": {"weight": w}}
        (tmp_path / f"{w}").mkdir()
        files.append(tmp_path / f"{w}" / "results.json")
        files[-1].write_text(json.dumps(r))
    for w, f in zip((0.01, 0.5), files):
        main([str(f), "--collect", str(tmp_path / "kept"), "--tag", f"_w{w}"])
    kept = {p.name: json.loads(p.read_text()) for p in (tmp_path / "kept").iterdir()}
    assert sorted(kept) == ["kdf_plus_w0.01-pnv-seed0.json", "kdf_plus_w0.5-pnv-seed0.json"]
    assert kept["kdf_plus_w0.5-pnv-seed0.json"]["settings"]["rehearsal_weight"] == 0.5
    assert kept["kdf_plus_w0.5-pnv-seed0.json"]["settings"]["method"] == {"rehearsal": {"weight": 0.5}}
    assert "| kdf_plus_w0.5 | pnv | 1 | 55.00 |" in capsys.readouterr().out


def test_paper_layout_bold_best_csv_and_figures(tmp_path, capsys):
    files = []
    for i, (m, b, mr, f) in enumerate(
        [
            ("kdf_plus", "pnv", 60.0, 1.0),
            ("finetune", "pnv", 50.0, 8.0),
            ("kdf_plus", "mink", 70.0, 2.0),
            ("finetune", "mink", 72.0, 9.0),
            ("lwf", "pnv", 66.0, 0.5),
        ]
    ):
        r = _result(m, 0, mr, f)
        r["backbone"] = b
        p = tmp_path / f"r{i}.json"
        p.write_text(json.dumps(r))
        files.append(str(p))
    main([*files, "--csv", str(tmp_path / "t.csv"), "--figures", str(tmp_path / "fig")])
    out = capsys.readouterr().out
    # Best per column in bold: finetune wins mR@1 on mink, lwf the pnv columns; kdf_plus the rest, overall 65 vs 61.
    assert "| kdf_plus | 70.00 | **2.00** | 60.00 | 1.00 | **65.00** | **1.50** |" in out
    assert "| finetune | **72.00** | 9.00 | 50.00 | 8.00 | 61.00 | 8.50 |" in out
    # lwf ran on pnv only: best there, but no overall mean (its 66 on one column would outrank 65).
    assert "| lwf | — | — | **66.00** | **0.50** | — | — |" in out
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].startswith("method,mink mR@1") and len(rows) == 4
    for name in ("recall_matrices.png", "first_domain_curves_pnv.png", "first_domain_curves_mink.png"):
        assert (tmp_path / "fig" / name).read_bytes()[:4] == b"\x89PNG"


def test_two_runs_of_one_seed_are_refused_or_the_newest_kept(tmp_path, capsys):
    """A stale run beside a fresh one must not count as a second seed."""
    import os

    import pytest

    files = []
    for i, mr in enumerate((44.0, 73.0)):  # an old config's run, then the current one
        (tmp_path / f"run{i}").mkdir()
        files.append(tmp_path / f"run{i}" / "results.json")
        files[-1].write_text(json.dumps(_result("finetune", 0, mr, 1.0)))
        os.utime(files[-1], (1000 + i, 1000 + i))
    with pytest.raises(SystemExit, match=r"run0.*run1.*finetune on pnv, seed 0.*--keep-newest"):
        main([str(f) for f in files])
    main([*map(str, files), "--keep-newest"])
    captured = capsys.readouterr()
    assert "| finetune | pnv | 1 | 73.00 |" in captured.out
    assert "dropping" in captured.err and "run0" in captured.err


def test_missing_or_foreign_files_are_named(tmp_path, capsys):
    import pytest

    good = tmp_path / "results.json"
    good.write_text(json.dumps(_result("kdf", 0, 45.0, 4.0)))
    (tmp_path / "broken.json").write_text('{"recall_at_1": [[')
    (tmp_path / "other.json").write_text('{"accuracy": 1}')
    partial = _result("kdf", 1, 45.0, 4.0)
    del partial["method"]
    (tmp_path / "partial.json").write_text(json.dumps(partial))
    (tmp_path / "run_folder").mkdir()
    for bad, says in [
        ("missing/results.json", "does not exist"),
        ("broken.json", "is not a results.json"),
        ("other.json", "holds no recall_at_1"),
        ("partial.json", "lacks method"),
        ("run_folder", "cannot be read"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main([str(good), str(tmp_path / bad)])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert bad in err and says in err


def test_split_val_tabulates_the_validation_figures_and_collect_keeps_them(tmp_path, capsys):
    with_val = {
        **_result("kdf", 0, 45.0, 4.0),
        "val": {
            "recall_at_1": [[70.0, None], [61.0, 80.0]],
            "mean_recall_at_1": 70.5,
            "forgetting": 9.0,
            "forgetting_common": 9.0,
            "untrained_recall_at_1": [20.0, 30.0],
            "mean_recall_at_1_curve": [1],
        },
    }
    src = tmp_path / "results.json"
    src.write_text(json.dumps(with_val))
    main([str(src), "--collect", str(tmp_path / "kept"), "--split", "val"])
    out = capsys.readouterr().out
    assert "Validation split" in out and "| kdf | pnv | 1 | 70.50 | 9.00 |" in out and "45.00" not in out
    kept = json.loads((tmp_path / "kept" / "kdf-pnv-seed0.json").read_text())
    assert kept["val"]["mean_recall_at_1"] == 70.5 and "mean_recall_at_1_curve" not in kept["val"]
    main([str(tmp_path / "kept" / "kdf-pnv-seed0.json")])  # the kept copy tabulates its test figures as before
    assert "| kdf | pnv | 1 | 45.00 | 4.00 |" in capsys.readouterr().out
    old = tmp_path / "old.json"
    old.write_text(json.dumps(_result("kdf", 1, 45.0, 4.0)))
    with pytest.raises(SystemExit, match="no validation figures"):
        main([str(old), "--split", "val"])


def test_a_paired_comparison_that_mixes_machines_or_commits_is_warned_about(tmp_path, capsys):
    amd = {"cpu": "AMD EPYC", "torch_threads": 1}
    rows = [
        ("finetune", 0, amd, "a" * 40),
        ("kdf", 0, amd, "a" * 40),
        ("kdf", 1, amd, "a" * 40),
        ("finetune", 1, {"cpu": "Intel Xeon", "torch_threads": 1}, "a" * 40),
        ("lwf", 1, amd, "b" * 40),
    ]
    files = []
    for k, (method, seed, machine, commit) in enumerate(rows):
        files.append(tmp_path / f"{k}.json")
        files[-1].write_text(
            json.dumps({**_result(method, seed, 50.0, 1.0), "machine": machine, "code_commit": commit})
        )
    main([str(f) for f in files])
    err = capsys.readouterr().err
    assert "pnv seed 1 mixes machines or commits" in err and "Intel Xeon" in err and "bbbbbbbbbbbb" in err
    assert "seed 0" not in err  # one machine and one commit: nothing to say


def _write(tmp_path, name, result):
    path = tmp_path / name
    path.write_text(json.dumps(result))
    return str(path)


def test_paired_differences_seed_by_seed(tmp_path, capsys):
    files = [
        _write(tmp_path, "f0.json", _result("finetune", 0, 40.0, 9.0)),
        _write(tmp_path, "f1.json", _result("finetune", 1, 44.0, 7.0)),
        _write(tmp_path, "k0.json", _result("kdf_plus", 0, 43.0, 4.0)),
        _write(tmp_path, "k1.json", _result("kdf_plus", 1, 45.0, 6.0)),
        _write(tmp_path, "k2.json", _result("kdf_plus", 2, 99.0, 0.0)),  # no fine-tuning seed 2: not paired
    ]
    main([*files, "--paired", "finetune", "--tables", "paired"])
    out = capsys.readouterr().out
    # Seed by seed: +3 and +1 (mean 2, std 1.41); F −5 and −1 (mean −3, std 2.83). Unpaired seed 2 left out.
    assert "| kdf_plus | pnv | 2 | 2.00 ± 1.41 | -3.00 ± 2.83 |" in out
    assert "| finetune | pnv |" not in out and "| method | backbone | seeds |" not in out  # only the paired table
    with pytest.raises(SystemExit):
        main([*files, "--paired", "lwf"])  # a baseline with no run


def test_render_fills_blocks_and_check_says_when_one_is_stale(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    for seed in (0, 1):
        _write(tmp_path / "runs", f"ft{seed}.json", _result("finetune", seed, 40.0 + seed, 5.0))
    doc = tmp_path / "doc.md"
    doc.write_text(
        "# Results\n\nText before.\n\n<!-- kdfplus-report runs/*.json --tables paper -->\n"
        "typed by hand\n<!-- /kdfplus-report -->\n\nText after.\n"
    )
    with pytest.raises(SystemExit) as stale:
        main(["--render", str(doc), "--check"])
    assert stale.value.code == 1 and "typed by hand" in doc.read_text()  # --check writes nothing
    with pytest.raises(SystemExit) as done:
        main(["--render", str(doc)])
    assert done.value.code == 0
    text = doc.read_text()
    assert "typed by hand" not in text and "| finetune | **40.50 ± 0.71** | **5.00 ± 0.00** |" in text
    assert text.startswith("# Results\n\nText before.\n") and text.endswith("<!-- /kdfplus-report -->\n\nText after.\n")
    with pytest.raises(SystemExit) as fresh:
        main(["--render", str(doc), "--check"])
    assert fresh.value.code == 0  # rendering twice changes nothing
    # A new run makes the block stale again.
    _write(tmp_path / "runs", "ft2.json", _result("finetune", 2, 60.0, 5.0))
    with pytest.raises(SystemExit) as again:
        main(["--render", str(doc), "--check"])
    assert again.value.code == 1 and "out of date" in capsys.readouterr().err


def test_render_refuses_a_pattern_that_matches_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- kdfplus-report nowhere/*.json -->\n<!-- /kdfplus-report -->\n")
    with pytest.raises(SystemExit):
        main(["--render", str(doc)])
    err = capsys.readouterr().err
    assert "doc.md" in err and "matches no file for nowhere/*.json" in err


def test_fusion_table_lists_each_seeds_weight_per_step(tmp_path, capsys):
    files = []
    for seed, alphas in ((0, {"2": 0.25}), (1, {"2": 0.0})):
        r = _result("kdf_plus_auto_fusion", seed, 50.0, 1.0)
        r["parts"] = {"fusion": {"alpha": alphas, "mode": "auto"}}
        files.append(_write(tmp_path, f"a{seed}.json", r))
    files.append(_write(tmp_path, "ft.json", _result("finetune", 0, 40.0, 9.0)))  # no fusion: no row
    main([*files, "--tables", "fusion"])
    out = capsys.readouterr().out
    assert "| kdf_plus_auto_fusion | pnv | auto | 0.25 / 0 |" in out and "| finetune |" not in out
    main([files[-1], "--tables", "fusion"])
    assert "No run among the files fuses" in capsys.readouterr().out
