"""The network learns on tiny data: a few gradient steps lower the loss, and a tiny model overfits
four samples until its roles match (the training loop itself: tests/training/)."""

from __future__ import annotations

import torch

from pvra_viz.models.data import TrainingViews, collate
from pvra_viz.models.loss import pvra_loss
from pvra_viz.models.network import PvraNet
from tests.models.conftest import tiny_config


def _batch(views, idx):
    return collate([views[i] for i in idx])


def test_a_few_gradient_steps_lower_the_loss(demo_small_dataset, demo_keypoints):
    torch.manual_seed(0)
    cfg = tiny_config()
    views = TrainingViews(demo_small_dataset, cfg, demo_keypoints, augment=False)
    net = PvraNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    batch = _batch(views, range(4))
    losses = []
    for _ in range(8):
        out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
        loss = pvra_loss(out, batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses


def test_a_tiny_model_overfits_four_samples_until_its_roles_match(demo_small_dataset, demo_keypoints):
    torch.manual_seed(0)
    cfg = tiny_config()
    views = TrainingViews(demo_small_dataset, cfg, demo_keypoints, augment=False)
    net = PvraNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    batch = _batch(views, [0, 2, 4, 6])  # one view of each step
    match = 0.0
    for step in range(400):
        net.train()
        out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
        loss = pvra_loss(out, batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 24:
            net.eval()
            with torch.no_grad():
                out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
            pred = out["seg"].argmax(-1)
            match = float((pred == batch["role"]).float().mean())
            # every role that is there is found, not only the dominant background
            found = all(bool(((pred == r) & (batch["role"] == r)).any()) for r in (1, 2))
            if match > 0.99 and found:
                break
    assert match > 0.99 and found, f"roles match on {match:.3f} of the points after {step + 1} steps"
