"""Bootstrap intervals and paired comparisons (issue 17): the vectorised bootstrap equals the
plain loop, is seeded, covers what it should; report.json/report.md carry them; what-if table."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from pvra_viz.cli import main
from pvra_viz.datasets import open_dataset
from pvra_viz.metrics.errors import SampleScore
from pvra_viz.metrics.intervals import N_RESAMPLES, SEED, bootstrap_ci, paired_comparison, resample_indices
from pvra_viz.metrics.summary import summarise
from pvra_viz.metrics.whatif import ACC_KEY, VARIANTS, whatif_summary
from tests.metrics.test_evaluate import _perturbed_csv
from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)


def _loop_bootstrap(x, mask, n_resamples=N_RESAMPLES, seed=SEED):
    """The textbook bootstrap, one resample at a time, with the same draws (the reference)."""
    n = len(x)
    idx = np.concatenate(list(resample_indices(n, n_resamples, seed)))  # the engine's draws, as indices
    stats = []
    for rows in idx:
        keep = mask[rows]
        stats.append(x[rows][keep].mean() if keep.any() else np.nan)
    return np.nanpercentile(np.array(stats), [2.5, 97.5])


def test_vectorised_bootstrap_is_the_plain_bootstrap_and_repeats():
    rng = np.random.default_rng(0)
    x = rng.random(300)
    mask = rng.random(300) > 0.2  # a figure over the evaluated samples only
    ci = bootstrap_ci(x, mask)
    np.testing.assert_allclose(ci, _loop_bootstrap(x, mask), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ci, bootstrap_ci(x.copy(), mask.copy()))  # seeded: the same every run
    assert N_RESAMPLES >= 1000
    many = bootstrap_ci(np.stack([x, 1 - x], axis=1), np.stack([mask, mask], axis=1))  # figures at once
    np.testing.assert_allclose(many[0], ci, atol=1e-12)


def test_interval_of_an_accuracy_has_the_binomial_width():
    hits = (np.arange(400) % 10 < 7).astype(float)  # accuracy 0.7 over 400 samples
    lo, hi = bootstrap_ci(hits)
    half = 1.96 * np.sqrt(0.7 * 0.3 / 400)
    assert lo < 0.7 < hi
    assert lo == pytest.approx(0.7 - half, abs=0.01) and hi == pytest.approx(0.7 + half, abs=0.01)


def _scores(method, e_steps):
    return [SampleScore(f"stage_1/{i}", method, 1, "t", "b", e_target=e, e_assembly=e, e_step=e)
            for i, e in enumerate(e_steps)]


def test_every_table2_value_has_its_interval():
    s = summarise(_scores("m", [0.01, 0.08, 0.12, 0.3, None, 0.18, 0.02, 0.14]))
    for key in ("target_auc", "assembly_auc", "sla_auc"):
        for definition in ("bop", "integral"):
            pair = s[key][definition]
            assert pair["ci95"][0] <= pair["value"] <= pair["ci95"][1]
            assert pair["with_failures_ci95"][0] <= pair["with_failures"] <= pair["with_failures_ci95"][1]
    for k, pair in s["step_acc"].items():
        assert pair["ci95"][0] <= pair["value"] <= pair["ci95"][1], k
    assert s["ssa"] is None and s["ssa_ci95"] is None  # no roles: no figure, no interval


def test_paired_comparison_counts_fixed_and_broken_samples():
    a = _scores("a", [0.05, 0.20, 0.30, 0.10, None, 0.12])
    b = _scores("b", [0.06, 0.10, 0.40, 0.25, 0.01, 0.12])
    b.append(SampleScore("stage_1/99", "b", 1, "t", "b", e_step=0.0))  # not in A: not compared
    c = paired_comparison(a, b)
    assert (c["a"], c["b"], c["samples"]) == ("a", "b", 6)
    assert c["fixed_by_b"] == ["stage_1/1", "stage_1/4"] and c["broken_by_b"] == ["stage_1/3"]
    acc = c[ACC_KEY]
    assert acc["a"] == pytest.approx(3 / 6) and acc["b"] == pytest.approx(4 / 6)
    assert acc["difference"] == pytest.approx(1 / 6)
    assert acc["ci95"][0] <= acc["difference"] <= acc["ci95"][1]
    same = paired_comparison(a, _scores("a2", [s.e_step for s in a]))
    assert same[ACC_KEY]["ci95"] == [0.0, 0.0] and same["sla_auc"]["ci95"] == [0.0, 0.0]
    assert same["fixed_by_b"] == same["broken_by_b"] == []


def test_whatif_summary_recomputes_each_figure_without_a_component():
    scores = _scores("m", [0.30, 0.20, 0.05, 0.10])
    for s, no_twist in zip(scores, [0.02, 0.18, 0.05, 0.01]):
        for v in VARIANTS[1:]:
            setattr(s, f"e_step_{v}", s.e_step)
        s.e_step_without_both_twist = no_twist
    w = whatif_summary(scores)
    assert w["samples"] == 4
    assert w["measured"][ACC_KEY] == pytest.approx(0.5) and w["without_both_twist"][ACC_KEY] == pytest.approx(0.75)
    assert w["without_target_tilt"] == w["measured"]


def _walk_values(node, path=""):
    if isinstance(node, dict):
        if "value" in node:
            yield path, node
        for k, v in node.items():
            yield from _walk_values(v, f"{path}.{k}")


def test_evaluate_reports_intervals_whatif_and_comparison(tiny_6dapose, tmp_path, capsys):
    ds = open_dataset(tiny_6dapose)
    _perturbed_csv(ds, tmp_path / "fp.csv", "stage_2/1")
    out = tmp_path / "eval"
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--pred", f"fp={tmp_path / 'fp.csv'}",
                 "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    found = list(_walk_values({"overall": report["overall"], "per_step": report["per_step"]}))
    assert len(found) > 40
    for path, node in found:  # every Table 2 value, overall and per step, has its interval
        assert "ci95" in node, path
        if node["value"] is not None:
            assert node["ci95"][0] <= node["value"] <= node["ci95"][1], path
    fp = report["overall"]["fp"]
    # The BOP CSV's errors are pure shifts: without the translation every sample passes.
    assert report["whatif"]["overall"]["fp"]["without_both_translation"][ACC_KEY] == 1.0
    assert report["whatif"]["overall"]["fp"]["measured"][ACC_KEY] == fp["step_acc"]["0.15"]["value"]
    (pair,) = report["comparisons"]
    samples = {r.split(",")[0] for r in (out / "samples.csv").read_text().splitlines()[1:]}
    assert pair["a"] == "gt" and pair["b"] == "fp" and pair["samples"] == 8 and pair["fixed_by_b"] == []
    assert "stage_2/1" in pair["broken_by_b"] and set(pair["broken_by_b"]) <= samples
    assert pair[ACC_KEY]["difference"] == pytest.approx(fp["step_acc"]["0.15"]["with_failures"] - 1.0)
    md = (out / "report.md").read_text()
    assert re.search(r"\| Step Acc\u2060?@0\.15d \(headline\) \| 1\.000 \[0\.676, 1\.000\] \(1\.000\) \| "
                     r"\d\.\d{3} \[\d\.\d{3}, \d\.\d{3}\] \(\d\.\d{3}\) \|", md)
    assert "| translation removed (both poses) | 1.000 / " in md and "## Paired comparisons" in md
    assert "| gt -> fp | 8 |" in md


def test_report_html_shows_method_names_and_sample_ids_as_written(tiny_6dapose, tmp_path, capsys):
    """The comparisons of report.html are built from the markdown table: its escapes (base\\_,
    2\\.0, word joiners) showed as text in the page."""
    ds = open_dataset(tiny_6dapose)
    _perturbed_csv(ds, tmp_path / "fp.csv", "stage_2/1")
    _perturbed_csv(ds, tmp_path / "gt.csv", "stage_1/0")
    out = tmp_path / "eval"
    assert main(["evaluate", str(tiny_6dapose), "--pred", f"base_={tmp_path / 'gt.csv'}", "--pred", f"2.0={tmp_path / 'fp.csv'}",
                 "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    page = (out / "report.html").read_text()
    section = page[page.index('<table class="comparisons">'):]
    section = section[:section.index("</ul>") if "</ul>" in section else len(section)]
    assert "base_ -&gt; 2.0" in section and "\\" not in section and "\u2060" not in section
    assert "stage_2/1" in section or "stage_1/0" in section


def test_the_html_shows_what_the_markdown_renders_for_awkward_names():
    from pvra_viz.markup import md_code, md_text
    from pvra_viz.metrics.report_html import _rendered

    for text in ("base_", "2.0", "a`b`c", "a\\*b", "<x>&y", "x|y", "stage_2/1", "http://x.org"):
        assert _rendered(md_text(text)) == text and _rendered(md_code(text)) == text, text
