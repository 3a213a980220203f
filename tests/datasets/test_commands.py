"""The synth and check-data commands, called as the CLI calls them."""

from __future__ import annotations

import argparse
import contextlib
import io
import json

import pytest

from pvra_viz.commands import check_data, synth
from pvra_viz.datasets import open_dataset


def call(module, argv: list[str]) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = module.run(parser.parse_args(argv))
    return rc, out.getvalue(), err.getvalue()


def test_modules_follow_the_command_convention():
    for module in (synth, check_data):
        assert module.__doc__.splitlines()[0].strip()
        assert callable(module.add_arguments) and callable(module.run)


def test_synth_then_check_data_in_each_layout(tmp_path, nema17_spec_path):
    for fmt in ("6dapose", "bop"):
        out = tmp_path / fmt
        rc, o, e = call(synth, ["--kit", str(nema17_spec_path), "--out", str(out), "--views-per-step", "2",
                                "--width", "128", "--height", "96", "--format", fmt, "--noise", "--distractors", "2",
                                "--quiet", "--seed", "4"])
        assert rc == 0, e
        assert "wrote 8 samples" in o
        ds = open_dataset(out)
        assert ds.layout == fmt and len(ds) == 8 and (ds.sample(1, 0).width, ds.sample(1, 0).height) == (128, 96)
        rc, o, e = call(check_data, [str(out)] + (["--kit", str(nema17_spec_path)] if fmt == "bop" else []))
        assert rc == 0, e
        lines = o.strip().splitlines()
        summary = json.loads(lines[-1])
        assert summary["samples"] == 8 and summary["failed"] == 0 and summary["reproj_mean_mm"] < 1
        assert any(line.startswith("step 1 (target sun_gear, base Nema17)") for line in lines)


def test_synth_defaults_to_the_demo_kit(tmp_path):
    rc, o, e = call(synth, ["--out", str(tmp_path / "d"), "--views-per-step", "1", "--width", "64", "--height", "48", "--quiet"])
    assert rc == 0, e
    ds = open_dataset(tmp_path / "d")
    assert ds.kit.name == "demo" and ds.layout == "6dapose" and len(ds) == 4


def test_synth_refuses_bad_input_plainly(tmp_path):
    rc, o, e = call(synth, ["--kit", str(tmp_path / "missing.json"), "--out", str(tmp_path / "x"), "--quiet"])
    assert rc == 2 and "cannot load kit" in e and "Traceback" not in e
    rc, o, e = call(synth, ["--out", str(tmp_path / "x"), "--width", "2", "--quiet"])
    assert rc == 2 and "width" in e
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    rc, o, e = call(synth, ["--out", str(tmp_path / "full"), "--views-per-step", "1", "--width", "64", "--height", "48", "--quiet"])
    assert rc == 2 and "not empty" in e and "--overwrite" in e
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def tree(folder) -> dict:
    """Every path under a folder with its bytes (files) or None (folders) and its mtime."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


SMALL = ["--views-per-step", "1", "--width", "64", "--height", "48", "--quiet"]


def test_synth_overwrite_refuses_a_folder_of_user_files(tmp_path):
    """`synth --out ~ --overwrite` (a typo away from ~/data) must not touch the home folder."""
    home = tmp_path / "home"
    (home / "thesis").mkdir(parents=True)
    (home / "thesis" / "chapter1.tex").write_text("months of work")
    (home / "notes.txt").write_text("mine")
    before = tree(home)
    rc, o, e = call(synth, ["--out", str(home), "--overwrite", *SMALL])
    assert rc == 2 and "Traceback" not in e
    assert "refusing to overwrite" in e and "pvra_synth.json" in e and "Nothing was changed" in e
    assert str(home) in e
    assert tree(home) == before  # every file and folder as it was, bytes and times
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home"]  # no temporary folder left beside it


def test_synth_overwrite_replaces_only_what_it_wrote(tmp_path):
    data = tmp_path / "data"
    rc, o, e = call(synth, ["--out", str(data), "--seed", "1", *SMALL])
    assert rc == 0, e
    rc, o, e = call(synth, ["--out", str(data), "--seed", "2", "--overwrite", *SMALL])
    assert rc == 0, e  # a dataset this generator wrote is replaced
    assert json.loads((data / "pvra_synth.json").read_text())["config"]["seed"] == 2
    (data / "my_checkpoints").mkdir()
    (data / "my_checkpoints" / "best.pt").write_bytes(b"weights")
    before = tree(data)
    rc, o, e = call(synth, ["--out", str(data), "--seed", "3", "--overwrite", *SMALL])
    assert rc == 2 and "did not write: my_checkpoints" in e and "Nothing was changed" in e
    assert tree(data) == before
    fake = tmp_path / "fake"  # a marker file alone does not make a folder the generator's
    fake.mkdir()
    (fake / "pvra_synth.json").write_text("{}")
    (fake / "keep.txt").write_text("mine")
    rc, o, e = call(synth, ["--out", str(fake), "--overwrite", *SMALL])
    assert rc == 2 and "did not write" in e and (fake / "keep.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, o, e = call(synth, ["--out", str(empty), "--overwrite", *SMALL])
    assert rc == 0 and len(open_dataset(empty)) == 4
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left behind


def test_check_data_bad_path_and_failures(tmp_path, nema17_6dapose, copy_of):
    rc, o, e = call(check_data, [str(tmp_path / "nothing")])
    assert rc == 2 and "no such folder" in e and "6DAPose" in e
    rc, o, e = call(check_data, [str(nema17_6dapose), "--limit", "0"])
    assert rc == 2
    root = copy_of(nema17_6dapose, tmp_path)
    (root / "stage_1" / "rgb" / "0.png").write_bytes(b"junk")
    rc, o, e = call(check_data, [str(root), "--quiet"])
    assert rc == 1
    assert "1 of 12 samples failed to load" in e
    summary = json.loads(o.strip().splitlines()[-1])
    assert summary["failed"] == 1 and summary["reproj_mean_mm"] < 1


@pytest.mark.parametrize("limit", [1, 4, 7])
def test_check_data_limit_spreads_over_steps(nema17_6dapose, limit):
    rc, o, e = call(check_data, [str(nema17_6dapose), "--limit", str(limit), "--quiet"])
    assert rc == 0
    assert json.loads(o.strip().splitlines()[-1])["samples"] == limit
    if limit >= 4:
        from pvra_viz.datasets.check import pick_keys

        assert {s for s, _ in pick_keys(open_dataset(nema17_6dapose), limit)} == {1, 2, 3, 4}


def test_datasets_import_neither_viser_nor_the_viewer():
    import subprocess
    import sys

    code = ("import sys, pvra_viz.datasets, pvra_viz.datasets.synth, pvra_viz.datasets.check, "
            "pvra_viz.datasets.demo_data, pvra_viz.commands.synth, pvra_viz.commands.check_data; "
            "bad = [m for m in sys.modules if m == 'viser' or m.startswith(('viser.', 'pvra_viz.viewer'))]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_synth_overwrite_keeps_a_user_file_inside_a_stage_folder(tmp_path):
    """Every file of the tree is checked against synth's manifest, not only the top-level names."""
    data = tmp_path / "data"
    rc, o, e = call(synth, ["--out", str(data), "--seed", "1", *SMALL])
    assert rc == 0, e
    listed = json.loads((data / ".pvra-viz-synth.json").read_text())["files"]
    assert "pvra_synth.json" in listed and any(name.startswith("stage_1/") for name in listed)
    stage = sorted(p for p in data.iterdir() if p.name.startswith("stage_"))[0]
    (stage / "my_labels.txt").write_text("hand-made labels")
    before = tree(data)
    rc, o, e = call(synth, ["--out", str(data), "--seed", "2", "--overwrite", *SMALL])
    assert rc == 2 and "Traceback" not in e
    assert f"did not write: {stage.name}/my_labels.txt" in e and "Nothing was changed" in e
    assert tree(data) == before
    (stage / "my_labels.txt").unlink()
    rgb = next(p for p in sorted(stage.rglob("*.png")))
    rgb.write_bytes(rgb.read_bytes() + b"x")  # a generated file the user edited counts as theirs
    before = tree(data)
    rc, o, e = call(synth, ["--out", str(data), "--seed", "2", "--overwrite", *SMALL])
    assert rc == 2 and "changed since the generator wrote them" in e and rgb.name in e
    assert tree(data) == before
