"""The paper's metrics (BOP definitions), exact and fast; imports no viewer code.

- :mod:`~pvra_viz.metrics.mssd`: MSSD with the part's symmetries, exact over continuous ones.
- :mod:`~pvra_viz.metrics.errors`: one prediction's errors (e_target, e_assembly, e_step, IoUs).
- :mod:`~pvra_viz.metrics.segmentation`: IoU per role and SSA (the absent-role rule).
- :mod:`~pvra_viz.metrics.accuracy`: Acc@k and both AUC definitions.
- :mod:`~pvra_viz.metrics.summary`: Table 2's figures of one method, failures counted both ways.
- :mod:`~pvra_viz.metrics.evaluate`: score methods on a dataset (progress, Stop, worker processes).
- :mod:`~pvra_viz.metrics.decompose`: a pose error as depth, lateral, tilt and twist about the insertion axis.
- :mod:`~pvra_viz.metrics.whatif`: the figures with one error component corrected.
- :mod:`~pvra_viz.metrics.intervals`: bootstrap intervals, paired comparison of two methods.
- :mod:`~pvra_viz.metrics.tables`: Table 2's rows, markdown and legend; the paired comparisons of an evaluation.
- :mod:`~pvra_viz.metrics.report`: report.md, report.json, samples.csv, curves.png; reading them back.
- :mod:`~pvra_viz.metrics.report_html`: report.html, the self-contained page to share.

The API the viewer and commands call: ``pvra_viz.metrics.evaluate.evaluate(dataset, methods, ...)``,
``pvra_viz.metrics.report.write_report(result, out_dir)`` and ``load_evaluation(out_dir)``.
"""

from pvra_viz.metrics.accuracy import accuracy, auc_bop, auc_integral
from pvra_viz.metrics.errors import SampleScore, score_sample
from pvra_viz.metrics.mssd import mssd_m, mssd_mm
from pvra_viz.metrics.segmentation import iou, ssa

__all__ = ["SampleScore", "score_sample", "mssd_m", "mssd_mm", "accuracy", "auc_bop", "auc_integral", "iou", "ssa"]
