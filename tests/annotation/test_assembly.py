"""Assembly-aware placement (issue 29.2 / 29.5): from the base alone, the parts assembled at a
step are placed by the kit's relations and snapped as one body."""

from __future__ import annotations

import numpy as np

from pvra_viz.annotation.assembly import placed_on_base, snap_assembled
from pvra_viz.annotation.snap import Snapper
from pvra_viz.datasets import open_dataset
from pvra_viz.metrics.mssd import mssd_m
from tests.annotation.test_snap import _dropped


def test_the_base_alone_places_every_assembled_part(nema17_bop):
    dataset = open_dataset(nema17_bop)
    for step in dataset.steps:
        sample = dataset.sample(step, 0)
        st = sample.kit.step(step)
        placed = placed_on_base(sample.kit, step, sample.T_cam_part[st.base])
        assert set(placed) == set(st.assembled)
        for name, T in placed.items():
            assert np.allclose(T, sample.T_cam_part[name], atol=1e-9), (step, name)


def test_a_dropped_base_snaps_the_assembled_group(noisy_nema17):
    rng = np.random.default_rng(1)
    snapper = Snapper()
    checked = 0
    for step in noisy_nema17.steps:
        for index in range(noisy_nema17.count(step)):
            sample = noisy_nema17.sample(step, index)
            st = sample.kit.step(step)
            if sample.mask(st.base).sum() < 150:
                continue
            T_drop = _dropped(sample.T_cam_part[st.base], sample.kit.parts[st.base], rng, max_m=0.01, max_deg=10)
            result = snap_assembled(snapper, sample, step, T_drop)
            for name, T in result.poses.items():
                part = sample.kit.parts[name]
                if sample.mask(name).sum() < 50:
                    continue  # hidden under the others: only the group's pose speaks for it
                error = mssd_m(part, T, sample.T_cam_part[name]) / part.diameter_m
                assert error <= 0.05, (sample.id, name, round(error, 3), result.group.note)
                checked += 1
    assert checked >= 10
