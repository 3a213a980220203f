"""The network learns on tiny data: a few gradient steps lower the loss, and a tiny model overfits
four samples until its roles match (the training loop itself: tests/training/)."""

from __future__ import annotations

import torch

from pvra_viz.models.data import TrainingViews, collate
from pvra_viz.models.loss import pvra_loss
from pvra_viz.models.network import PvraNet
from tests.models.conftest import tiny_config


def _tiny_net(dataset, keypoints, views_idx, lr: float):
    """A seeded tiny network, its optimiser, and one batch of ``views_idx`` of ``dataset``."""
    torch.manual_seed(0)
    cfg = tiny_config()
    views = TrainingViews(dataset, cfg, keypoints, augment=False)
    net = PvraNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    return net, opt, collate([views[i] for i in views_idx])


def _step(net, opt, batch) -> float:
    """One gradient step on ``batch``; returns its loss."""
    out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
    loss = pvra_loss(out, batch)["loss"]
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item()


def test_a_few_gradient_steps_lower_the_loss(demo_small_dataset, demo_keypoints):
    net, opt, batch = _tiny_net(demo_small_dataset, demo_keypoints, range(4), lr=3e-3)
    losses = [_step(net, opt, batch) for _ in range(8)]
    assert losses[-1] < 0.8 * losses[0], losses


def test_a_tiny_model_overfits_four_samples_until_its_roles_match(demo_small_dataset, demo_keypoints):
    net, opt, batch = _tiny_net(demo_small_dataset, demo_keypoints, [0, 2, 4, 6], lr=5e-3)  # one view per step
    match = 0.0
    for step in range(400):
        net.train()
        _step(net, opt, batch)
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
