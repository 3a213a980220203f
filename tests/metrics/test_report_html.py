"""report.html written through the API (issue 17): the worst samples drawn for methods given as
objects or as --pred specs, and a report written without them says so (the browser test opens
the command's report)."""

from __future__ import annotations

import re

from pvra_viz.datasets import open_dataset
from pvra_viz.metrics.evaluate import evaluate
from pvra_viz.metrics.report import write_report
from pvra_viz.metrics.report_html import N_WORST, worst_scores, worst_tiles

from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)


def test_worst_tiles_from_specs_and_a_report_without_them(tiny_6dapose, tmp_path):
    ds = open_dataset(tiny_6dapose)
    result = evaluate(ds, ["gt"])
    tiles = worst_tiles(result, ds, ["gt"])  # a spec string: resolved, drawn, closed
    expected = [s.sample_id for s in worst_scores(result, "gt")]
    assert len(expected) == N_WORST and [t.sample_id for t in tiles["gt"]] == expected
    assert all(t.png[:8] == b"\x89PNG\r\n\x1a\n" and "e_step = 0.000, pass" in t.caption for t in tiles["gt"])
    page = write_report(result, tmp_path / "with", tiles=tiles)["report.html"].read_text()
    assert len(re.findall(r'<img class="tile-image" alt="gt on [^"]+" src="data:image/png;base64,', page)) == N_WORST
    assert "http://" not in page and "https://" not in page  # nothing to fetch
    page = write_report(result, tmp_path / "without")["report.html"].read_text()
    assert 'class="tile-image"' not in page and "images are not in this report" in page
