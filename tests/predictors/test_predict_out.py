"""`pvra-viz predict --out FILE.jsonl` writes FILE.npz beside it: neither may replace a file of the
user's, with or without --overwrite (which replaces only a previous records file and its arrays)."""

from __future__ import annotations

from pvra_viz.cli import main
from pvra_viz.predictors.records import read_records

from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)


def _snapshot(folder):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def _predict(data, out, *extra):
    return main(["predict", "--pred", "gt", "--data", str(data), "--out", str(out), "--limit", "2", "--quiet", *extra])


def test_the_users_npz_beside_the_records_file_is_never_replaced(tiny_6dapose, tmp_path, capsys):
    (tmp_path / "preds.npz").write_bytes(b"PK my own arrays")
    before = _snapshot(tmp_path)
    for extra in ((), ("--overwrite",)):
        assert _predict(tiny_6dapose, tmp_path / "preds.jsonl", *extra) == 2
        err = capsys.readouterr().err
        assert f"{tmp_path / 'preds.npz'}: exists" in err and "Traceback" not in err
        assert _snapshot(tmp_path) == before


def test_overwrite_replaces_only_a_records_file_and_its_own_arrays(tiny_6dapose, tmp_path, capsys):
    out = tmp_path / "preds.jsonl"
    assert _predict(tiny_6dapose, out) == 0
    assert (tmp_path / "preds.npz").is_file() and len(read_records(out)) == 2
    before = _snapshot(tmp_path)
    assert _predict(tiny_6dapose, out) == 2
    assert "exists (pass --overwrite" in capsys.readouterr().err and _snapshot(tmp_path) == before
    assert _predict(tiny_6dapose, out, "--overwrite") == 0  # our own records and arrays are replaced
    assert len(read_records(out)) == 2
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "preds.jsonl").write_text('{"my": "own log"}\n')
    before = _snapshot(mine)
    assert _predict(tiny_6dapose, mine / "preds.jsonl", "--overwrite") == 2
    assert "is not a pvra-viz prediction records file" in capsys.readouterr().err
    assert _snapshot(mine) == before
