"""What-if: which error component costs the accuracy.

For each method (and step), Step Acc@0.15d and SLA-AUC (BOP's definition) as measured, and
recomputed from the what-if errors :mod:`~pvra_viz.metrics.errors` keeps per sample: e_step with one
component (translation, tilt, twist; :mod:`~pvra_viz.metrics.decompose`) of the estimate replaced
by the ground truth's, in the target pose, the assembled pose, or both. Over the samples the method
evaluated (both poses given); a large rise when one component is removed says that component is
what fails (and which head and loss to fix).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pvra_viz.markup import md_text
from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD, accuracy, auc_bop
from pvra_viz.metrics.decompose import COMPONENTS
from pvra_viz.metrics.errors import WHATIF_SCOPES

ACC_KEY = f"step_acc_{HEADLINE_THRESHOLD:.2f}"
VARIANTS = ("measured",) + tuple(f"without_{scope}_{c}" for scope in WHATIF_SCOPES for c in COMPONENTS)
SCOPE_LABELS = {"target": "target pose", "assembly": "assembled pose", "both": "both poses"}


def variant_label(variant: str) -> str:
    """'measured', or e.g. 'twist removed (target pose)'."""
    if variant == "measured":
        return "measured"
    _, scope, component = variant.split("_", 2)
    return f"{component} removed ({SCOPE_LABELS[scope]})"


def whatif_summary(scores: Sequence) -> dict:
    """``{"samples": n, "<variant>": {"step_acc_0.15": x, "sla_auc": y}}`` for every variant of
    :data:`VARIANTS` over the evaluated samples of one method (None without any)."""
    scores = [s for s in scores if getattr(s, "readable", True) and s.e_step is not None]
    out: dict = {"samples": len(scores)}
    for variant in VARIANTS:
        attr = "e_step" if variant == "measured" else f"e_step_{variant}"
        e = np.array([getattr(s, attr) for s in scores if getattr(s, attr, None) is not None], dtype=float)
        out[variant] = {ACC_KEY: accuracy(e, HEADLINE_THRESHOLD) if e.size else None,
                        "sla_auc": auc_bop(e) if e.size else None}
    return out


def whatif_table(result) -> dict:
    """``{"overall": {method: summary}, "per_step": {"<step>": {method: summary}}}`` of an
    EvaluationResult (the report.json ``whatif`` entry)."""
    steps = sorted({s.step for s in result.scores})
    return {"overall": {m: whatif_summary(result.scores_of(m)) for m in result.method_names},
            "per_step": {str(t): {m: whatif_summary(result.scores_of(m, t)) for m in result.method_names} for t in steps}}


def _f(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def whatif_markdown(table: dict) -> list[str]:
    """The what-if table as markdown lines: one row per variant, per method the two figures."""
    lines = []
    for scope_name, by_method in [("All steps", table["overall"])] + [(f"Step {t}", v) for t, v in table["per_step"].items()]:
        names = list(by_method)
        lines += [f"### {scope_name}", "", "| estimate | " + " | ".join(f"{md_text(m)}: Acc@0.15d / SLA-AUC" for m in names) + " |",
                  "|---|" + "---|" * len(names)]
        for variant in VARIANTS:
            cells = [f"{_f(by_method[m][variant][ACC_KEY])} / {_f(by_method[m][variant]['sla_auc'])}" for m in names]
            lines.append(f"| {variant_label(variant)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines
