"""Validation during training: the epoch's weights through the same inference path as
``pvra-viz predict`` (voting and fit included), scored by :mod:`pvra_viz.metrics`.

This is why training sits above predictors and metrics: the network alone (``pvra_viz.models``)
knows neither.
"""

from __future__ import annotations


def epoch_predictor(net, config: dict, epoch: int, it: int, best: float, device: str):
    """A :class:`~pvra_viz.predictors.pvra.PvraPredictor` on ``net``'s current weights, as if they
    had been saved as a checkpoint with ``config`` and read back (nothing is written)."""
    from pvra_viz.models.checkpoint import Checkpoint
    from pvra_viz.predictors.pvra import PvraPredictor

    return PvraPredictor(Checkpoint(None, epoch, it, best, net.state_dict(), None,
                                    {**config, "format": "pvra-viz-checkpoint", "format_version": 1}), device=device)


def validate(predictor, dataset, keys) -> dict:
    """The predictor on ``keys`` of ``dataset``, scored: the metrics module's summary."""
    from pvra_viz.datasets import SampleError
    from pvra_viz.metrics.errors import score_sample
    from pvra_viz.metrics.summary import summarise

    scores = []
    for step, index in keys:
        try:
            sample = dataset.sample(step, index)
        except SampleError:
            continue
        scores.append(score_sample(sample, predictor.predict(sample)))
    return summarise(scores)


def headline(summary: dict) -> dict:
    """The three figures training reports: SSA, Step Acc@0.15d and SLA-AUC (BOP-style), the last
    two with failures counted as misses."""
    return {"ssa": summary.get("ssa"), "acc_0.15": summary["step_acc"]["0.15"]["with_failures"],
            "sla_auc": summary["sla_auc"]["bop"]["with_failures"], "evaluated": summary["evaluated"],
            "samples": summary["samples"]}
