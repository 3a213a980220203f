"""The Evaluation view's analysis numbers (pvra_viz.analysis): every bin and cell holds exactly
the samples behind it."""

from __future__ import annotations

import numpy as np
import pytest

from pvra_viz import analysis
from pvra_viz.triage import Row, read_samples_csv


def _row(method, sid, e, step=1, target="gear", **extra) -> Row:
    r = Row(method=method, sample_id=sid, step=step, target=target, base="motor", e_step=e,
            passed=e is not None and e < 0.15)
    for k, v in extra.items():
        setattr(r, k, v)
    return r


def test_histogram_bins_hold_exactly_their_samples():
    rows = [_row("A", "s1", 0.0), _row("A", "s2", 0.149), _row("A", "s3", 0.15), _row("A", "s4", 0.174),
            _row("A", "s5", 0.7), _row("A", "s6", None), _row("B", "s1", 0.01), _row("B", "s2", 0.5)]
    h = analysis.histogram(rows)
    assert h.n_bins == 22 and h.bin_labels[6] == "0.150-0.175" and h.bin_labels[20] == ">= 0.500"
    assert h.bin_labels[21] == "no pose"
    assert h.counts["A"][0] == 1 and h.counts["A"][5] == 1 and h.counts["A"][6] == 2
    assert h.counts["A"][20] == 1 and h.counts["A"][21] == 1 and sum(h.counts["A"]) == 6
    assert h.counts["B"][0] == 1 and h.counts["B"][20] == 1 and sum(h.counts["B"]) == 2
    # 0.15 is a miss (BOP's rule: correct below k), so it sits in the bin above the threshold.
    assert h.cells[("A", 6)].keys == (("A", "s3"), ("A", "s4"))
    assert h.cells[("A", 21)].keys == (("A", "s6"),) and "without a pose" in h.cells[("A", 21)].label
    assert ("A", 1) not in h.cells  # empty bins have no cell (nothing to open)
    assert h.cells[("B", 20)].keys == (("B", "s2"),)


def test_part_table_per_step_and_target_with_intervals():
    rows = [_row("A", "a", 0.05, 1, "gear"), _row("A", "b", 0.30, 1, "gear"), _row("A", "c", None, 1, "gear"),
            _row("A", "d", 0.10, 2, "cover"), _row("B", "a", 0.01, 1, "gear")]
    seen = []

    def interval(outcomes):
        seen.append(outcomes.tolist())
        return float(outcomes.min()), float(outcomes.max())
    t = analysis.part_table(rows, interval)
    assert t.methods == ["A", "B"] and t.groups == [(1, "gear"), (2, "cover")]
    c = t.cells[(1, "gear", "A")]
    assert (c.n_rows, c.n_evaluated, c.accuracy, c.median_e_step) == (3, 2, 0.5, pytest.approx(0.175))
    assert c.interval == (0.0, 1.0) and [1.0, 0.0] in seen  # the interval sees the evaluated samples' outcomes
    assert c.cell.keys == (("A", "a"), ("A", "b"), ("A", "c"))
    assert c.text() == "2 / 3 · 0.500 [0.000, 1.000] · 0.175"
    md = t.markdown().splitlines()
    assert md[0] == "| step | target | A | B |"
    assert md[2] == "| 1 | gear | 2 / 3 · 0.500 [0.000, 1.000] · 0.175 | 1 / 1 · 1.000 [1.000, 1.000] · 0.010 |"
    assert md[3].startswith("| 2 | cover | 1 / 1 · 1.000") and md[3].endswith("| - |")
    plain = analysis.part_table(rows)  # no interval engine: the cell shows none
    assert plain.cells[(1, "gear", "A")].text() == "2 / 3 · 0.500 · 0.175"


def _roles(**counts):
    out = {f"roles_{t}_as_{p}": 0 for t in analysis.ROLES for p in analysis.ROLES}
    out.update(counts)
    return out


def test_confusion_sums_points_and_cells_list_samples_with_such_points():
    rows = [_row("A", "s1", 0.1, **_roles(roles_target_as_target=90, roles_target_as_base=10, roles_base_as_base=50)),
            _row("A", "s2", 0.2, **_roles(roles_target_as_target=100, roles_background_as_background=300,
                                         roles_background_as_target=5)),
            _row("A", "s3", None),  # no role counts: left out
            _row("B", "s1", 0.1)]
    [c] = analysis.confusions(rows)
    assert c.method == "A" and c.n_samples == 2
    assert c.counts.tolist() == [[190, 10, 0], [0, 50, 0], [5, 0, 300]]
    f = c.fractions()
    assert f[0].tolist() == pytest.approx([0.95, 0.05, 0.0]) and f[2, 0] == pytest.approx(5 / 305)
    assert c.cells[("target", "base")].keys == (("A", "s1"),)
    assert c.cells[("background", "target")].keys == (("A", "s2"),)
    assert c.cells[("target", "target")].keys == (("A", "s1"), ("A", "s2"))
    assert ("base", "target") not in c.cells
    assert "| **target** | 190 (0.950) | 10 (0.050) | 0 (0.000) |" in c.markdown()


def test_compare_two_evaluations():
    a = [_row("pvra", "s1", 0.05), _row("pvra", "s2", 0.30), _row("pvra", "s3", 0.10), _row("pvra", "s4", None),
         _row("pvra", "only_a", 0.2), _row("gt", "s1", 0.0)]
    b = [_row("icp", "s1", 0.04), _row("icp", "s2", 0.10), _row("icp", "s3", 0.40), _row("icp", "s4", 0.12)]
    c = analysis.compare(a, "pvra", b, "icp")
    assert c.n_common == 4 and c.sample_ids == ["s1", "s2", "s3"] and c.no_pose == 1
    assert c.e_a.tolist() == [0.05, 0.30, 0.10] and c.e_b.tolist() == [0.04, 0.10, 0.40]
    # Fixed: A's rows (no pose first, then the worst); broken: B's rows.
    assert c.fixed.keys == (("pvra", "s4"), ("pvra", "s2")) and c.broken.keys == (("icp", "s3"),)
    assert "fixed by B: 2" in c.markdown() and "broken by B: 1" in c.markdown()
    # The paired figures: Step Acc@0.15d on the 4 common samples, failures as misses: A 2/4, B 3/4.
    acc = c.paired["step_acc_0.15"]
    assert (acc["a"], acc["b"], acc["difference"]) == (0.5, 0.75, 0.25)
    lo, hi = acc["ci95"]
    assert lo <= 0.25 <= hi
    assert "Step Acc@0.15d 0.500 -> 0.750 (+0.250 [" in c.summary()


def test_paired_comparisons_within_one_evaluation():
    rows = [_row("A", "s1", 0.05), _row("A", "s2", 0.30), _row("B", "s1", 0.20), _row("B", "s2", 0.01),
            _row("C", "s1", 0.01)]
    pairs = analysis.paired_comparisons(rows)
    assert [(p.label_a, p.label_b) for p in pairs] == [("A", "B"), ("A", "C"), ("B", "C")]
    ab = pairs[0]
    assert ab.fixed.keys == (("A", "s2"),) and ab.broken.keys == (("B", "s1"),)
    assert pairs[2].fixed.keys == (("B", "s1"),) and pairs[2].n_common == 1


def test_whatif_fixes_are_the_failing_samples_that_pass_without_the_component():
    rows = [_row("A", "s1", 0.30, e_step_without_target_twist=0.05, e_step_without_target_tilt=0.29),
            _row("A", "s2", 0.20, e_step_without_target_twist=0.18, e_step_without_target_tilt=0.10),
            _row("A", "s3", 0.05, e_step_without_target_twist=0.01, e_step_without_target_tilt=0.05),
            _row("A", "s4", None)]
    w = analysis.whatif(rows)
    assert w.fixes[("A", "without_target_twist")].keys == (("A", "s1"),)
    assert w.fixes[("A", "without_target_tilt")].keys == (("A", "s2"),)
    assert ("A", "without_assembly_twist") not in w.fixes
    assert w.summaries["A"]["measured"]["step_acc_0.15"] == pytest.approx(1 / 3)
    assert w.summaries["A"]["without_target_twist"]["step_acc_0.15"] == pytest.approx(2 / 3)
    md = w.markdown()
    assert "| twist removed (target pose) | 0.667 / " in md and "(1) |" in md
    assert analysis.whatif([_row("A", "s1", 0.3)]) is None  # an older samples.csv: no what-if columns


def test_histogram_of_a_real_samples_csv(tmp_path):
    path = tmp_path / "samples.csv"
    path.write_text("method,sample_id,step,target,base,e_step,pass,failure\n"
                    "m,x1,1,gear,motor,0.01,1,\nm,x2,1,gear,motor,,0,voting failed\nm,x3,2,cover,gear,0.16,0,\n")
    h = analysis.histogram(read_samples_csv(path))
    assert h.counts["m"][0] == 1 and h.counts["m"][6] == 1 and h.counts["m"][21] == 1
    assert np.isclose(h.edges[-1], analysis.HIST_MAX)
