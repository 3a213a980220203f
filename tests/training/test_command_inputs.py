"""Counts and steps the network commands take from the command line: what is out of range is one
line naming the option, before anything is read or written."""

from __future__ import annotations

import pytest


def test_a_limit_below_one_and_a_step_the_dataset_lacks_are_one_line(demo_small, tmp_path, capsys):
    """--limit -3 wrote nothing and said it wrote 0 (predict) or failed deep in numpy (train,
    prepare); a step the dataset lacks was a traceback in predict."""
    from pvra_viz.cli import main

    for argv in (["predict", "--pred", "gt", "--data", str(demo_small), "--out", str(tmp_path / "p.jsonl")],
                 ["train", "--data", str(demo_small), "--out", str(tmp_path / "run")],
                 ["prepare", str(demo_small)]):
        with pytest.raises(SystemExit) as e:
            main([*argv, "--limit", "-3"])
        assert e.value.code == 2
        assert "argument --limit: expected a positive integer, got '-3'" in capsys.readouterr().err
    rc = main(["predict", "--pred", "gt", "--data", str(demo_small), "--steps", "9", "--out", str(tmp_path / "p.jsonl")])
    err = capsys.readouterr().err
    assert rc == 2 and "step" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "p.jsonl").exists()
