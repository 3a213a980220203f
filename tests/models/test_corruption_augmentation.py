"""Issue 28.4: ``train --corruption-rate R`` reads that share of each epoch's views through a random
corruption and severity, seeded per (seed, epoch, view): the supervision follows the corruption
(an occluder's pixels are background), rate 0 is training as before, and a seed repeats."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pvra_viz.models.data import TrainingViews
from pvra_viz.roles import ROLE_TARGET
from tests.models.conftest import tiny_config


def test_rate_zero_is_training_as_before_and_rate_one_corrupts_every_view(demo_small_dataset, demo_keypoints):
    cfg = tiny_config()
    clean = TrainingViews(demo_small_dataset, cfg, demo_keypoints, seed=1)
    same = TrainingViews(demo_small_dataset, cfg, demo_keypoints, seed=1, corruption_rate=0.0)
    for i in range(3):
        a, b = clean[i], same[i]
        assert all(torch.equal(a[k], b[k]) for k in a)
    occluded = TrainingViews(demo_small_dataset, cfg, demo_keypoints, seed=1, corruption_rate=1.0, corruptions=("occlusion",))
    fewer = 0
    for i in range(len(occluded)):
        name, severity = occluded.corruption_of(i)
        assert name == "occlusion" and 1 <= severity <= 5
        v_clean = clean.view(i)
        v_occ = occluded._corrupted_view(i, name, severity)
        target = lambda v: int((v.role == ROLE_TARGET).sum())  # noqa: E731
        fewer += target(v_occ) < target(v_clean)
    assert fewer >= len(occluded) - 1  # the occluder's pixels are background in the supervision too


def test_the_draw_is_seeded_per_epoch_and_view(demo_small_dataset, demo_keypoints):
    cfg = tiny_config()
    views = TrainingViews(demo_small_dataset, cfg, demo_keypoints, seed=3, corruption_rate=0.5)
    first = [views.corruption_of(i) for i in range(len(views))]
    assert first == [views.corruption_of(i) for i in range(len(views))]
    assert 0 < sum(c is not None for c in first) < len(views)  # about half, on 8 views
    views.set_epoch(1)
    assert [views.corruption_of(i) for i in range(len(views))] != first
    validation = TrainingViews(demo_small_dataset, cfg, demo_keypoints, augment=False, corruption_rate=1.0)
    assert all(validation.corruption_of(i) is None for i in range(len(validation)))  # validation stays clean
    with pytest.raises(ValueError, match="unknown corruption 'fog'"):
        TrainingViews(demo_small_dataset, cfg, demo_keypoints, corruptions=("fog",))
    with pytest.raises(ValueError, match="between 0 and 1"):
        TrainingViews(demo_small_dataset, cfg, demo_keypoints, corruption_rate=1.5)
    assert np.isfinite(views[0]["xyz"].numpy()).all()
