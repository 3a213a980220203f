"""The RGB stream's space-to-depth stem: the full image folded 2x2 into channels, at the cost of
the half-size image. A resized-image network's weights, folded, compute the same point features
from the full image, also through the predictor; an odd-sized image works."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from pvra_viz.models.network import ResNetStream, fold_stem_weights
from tests.models.conftest import tiny_config


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Smooth and sharp content both: a gradient and random blocks.
    img = rng.random((h, w, 3)).astype(np.float32)
    img[: h // 2] *= np.linspace(0, 1, w, dtype=np.float32)[None, :, None]
    return img


def _tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None]


def test_folded_weights_compute_the_resized_networks_features_from_the_full_image():
    torch.manual_seed(0)
    resized = ResNetStream(tiny_config(image_scale=0.5)).eval()
    folded = ResNetStream(tiny_config(image_scale=1.0, cnn_stem_input="space_to_depth")).eval()
    state = resized.state_dict()
    assert folded.conv1.weight.shape[1] == 12 and state["conv1.weight"].shape[1] == 3
    folded.load_state_dict({**state, "conv1.weight": fold_stem_weights(state["conv1.weight"])})

    full = _image(96, 128)
    half = cv2.resize(full, (64, 48), interpolation=cv2.INTER_AREA)  # what preprocess feeds at 0.5
    u = np.array([3.0, 40.5, 77.0, 127.0]); v = np.array([0.0, 20.0, 60.5, 95.0])
    uv_full = torch.tensor(np.stack([u, v], 1), dtype=torch.float32)[None]
    uv_half = (uv_full + 0.5) * 0.5 - 0.5  # preprocess.net_input's pixel centres at 0.5
    with torch.no_grad():
        a = resized(_tensor(half), uv_half)
        b = folded(_tensor(full), uv_full)
    assert a.shape == b.shape == (1, 16, 4)
    torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
    # ... and it sees more than the half-size image: detail inside a 2x2 block changes its features.
    detail = full.copy()
    detail[20:22, 40:42] = detail[20:22, 40:42][::-1, ::-1]  # under the second point: same block mean
    assert np.allclose(cv2.resize(detail, (64, 48), interpolation=cv2.INTER_AREA), half, atol=1e-6)
    torch.nn.init.normal_(folded.conv1.weight)  # weights that tell a block's pixels apart
    with torch.no_grad():
        c, d = folded(_tensor(full), uv_full), folded(_tensor(detail), uv_full)
    assert not torch.allclose(c, d)


def test_an_odd_sized_image_is_padded_not_refused():
    net = ResNetStream(tiny_config(image_scale=1.0, cnn_stem_input="space_to_depth")).eval()
    with torch.no_grad():
        out = net(_tensor(_image(95, 127)), torch.tensor([[[126.0, 94.0], [0.0, 0.0]]]))
    assert out.shape == (1, 16, 2) and torch.isfinite(out).all()


def test_an_unknown_stem_input_names_the_field():
    with pytest.raises(ValueError, match="cnn_stem_input.*space_to_depth"):
        ResNetStream(tiny_config(cnn_stem_input="bicubic"))


def _checkpoint(path, cfg, state, dataset, keypoints):
    from pvra_viz.models.checkpoint import save_checkpoint

    kit = dataset.kit
    config = {"model": cfg.to_dict(), "kit": {"name": kit.name, "order": list(kit.order)},
              "keypoints": keypoints.to_config(), "offset_normalisation": cfg.offset_normalisation,
              "training": {}, "pvra_viz_version": "test"}
    return save_checkpoint(path, epoch=0, it=0, best_prec=0.0, model_state=state, optimizer_state=None, config=config)


def test_the_predictor_feeds_a_space_to_depth_checkpoint_the_full_image(demo_small_dataset, demo_keypoints, tmp_path):
    """End to end through the predictor: a resized-image checkpoint and its folded twin (the same
    weights, conv1 folded, image_scale 1.0) label every point alike; so the predictor hands the
    folded network the full image, and the stem is what the trainer's --init starts from."""
    from pvra_viz.models.network import PvraNet
    from pvra_viz.predictors.pvra import PvraPredictor

    n_steps = demo_small_dataset.kit.n_steps
    half_cfg = tiny_config(n_steps=n_steps, image_scale=0.5)
    full_cfg = tiny_config(n_steps=n_steps, image_scale=1.0, cnn_stem_input="space_to_depth")
    torch.manual_seed(0)
    state = PvraNet(half_cfg).state_dict()
    folded = {**state, "rgb.conv1.weight": fold_stem_weights(state["rgb.conv1.weight"])}
    a_path = _checkpoint(tmp_path / "half.pth.tar", half_cfg, state, demo_small_dataset, demo_keypoints)
    b_path = _checkpoint(tmp_path / "s2d.pth.tar", full_cfg, folded, demo_small_dataset, demo_keypoints)
    sample = demo_small_dataset.sample(2, 1)
    a, b = PvraPredictor(a_path).predict(sample), PvraPredictor(b_path).predict(sample)
    np.testing.assert_array_equal(a.pixel, b.pixel)
    np.testing.assert_allclose(b.role_prob, a.role_prob, atol=1e-4)
