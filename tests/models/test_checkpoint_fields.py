"""A checkpoint whose fields have the wrong type (config.kit a list, epoch "x", a model size that
is a string) is refused by the CLI with one line naming the file and the field, never a traceback."""

from __future__ import annotations

import copy

import pytest
import torch

from pvra_viz.cli import main
from pvra_viz.predictors.pvra import demo_checkpoint_path

from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)


def _edit(d, field, value):
    d = copy.deepcopy(d)
    *path, last = field.split(".")
    holder = d
    for key in path:
        holder = holder[key]
    holder[last] = value
    return d


@pytest.mark.parametrize("field, value, message", [
    ("config.kit", ["Nema17", "sun_gear"], "field 'config.kit' must be an object"),
    ("config.kit.order", "Nema17", "field 'config.kit.order' must be a list of part names"),
    ("epoch", "x", "field 'epoch' must be a non-negative integer, got 'x'"),
    ("it", 1.5, "field 'it' must be a non-negative integer"),
    ("best_prec", "high", "field 'best_prec' must be a number"),
    ("config.model.n_points", "many", "field 'n_points' must be like 2048 (int), got 'many'"),
    ("config.model.sa_mlps", [["a"]], "field 'sa_mlps'"),
])
def test_a_checkpoint_field_of_the_wrong_type_is_one_line_naming_file_and_field(tiny_6dapose, tmp_path, capsys,
                                                                                 field, value, message):
    good = torch.load(demo_checkpoint_path(), weights_only=True)
    bad = tmp_path / "bad.pth.tar"
    torch.save(_edit(good, field, value), bad)
    for argv in (["predict", "--checkpoint", str(bad), "--data", str(tiny_6dapose), "--out", str(tmp_path / "p.jsonl"),
                  "--quiet"],
                 ["evaluate", str(tiny_6dapose), "--pred", f"m={bad}", "--out", str(tmp_path / "e"), "--quiet"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and f"{bad}: " in err and message in err, err
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p.jsonl").exists() and not (tmp_path / "e").exists()
