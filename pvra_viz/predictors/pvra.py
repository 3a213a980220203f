"""The PVRA network as a Predictor: one sample -> preprocessing -> network -> voting -> two poses.

Per sample: the points the network sees (``models.preprocess``), its per-point roles and
probabilities, the votes of the target-labelled points for the K keypoints at the target's
current pose (KpOF) and of the base-labelled points for the keypoints at its assembled pose
(AKpOF), the modes found by mean-shift, and each pose by a least-squares fit of the model
keypoints (stored in the checkpoint) to the modes. Too few points of a role, or voting that
finds fewer than 3 keypoints, is a failure with its reason.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from pvra_viz.predictors import Prediction, failed
from pvra_viz.predictors.voting import pose_from_votes
from pvra_viz.roles import ROLE_BASE, ROLE_TARGET

DEMO_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "demo" / "pvra_demo_small.pth.tar"


_DEVICE = ["cpu"]  # where a checkpoint made without a device runs (use_device: --device of evaluate / predict)


def use_device(device: str) -> None:
    """Run the networks of checkpoints loaded from now on in this process on ``device`` ('cpu',
    'cuda', 'cuda:1'): the registry builds them from ``--pred`` text, which names no device."""
    import torch

    try:
        torch.device(device)
    except RuntimeError as e:  # a malformed name, said now rather than at the first sample
        raise ValueError(f"--device {device!r}: {e}") from None
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: this torch has no CUDA device (torch {torch.__version__})")
    _DEVICE[0] = device


def demo_checkpoint_path() -> Path:
    """The checkpoint shipped with the package (trained on the demo kit; see docs/models-and-training.md)."""
    return DEMO_CHECKPOINT


def decode(out: dict, xyz: np.ndarray, pixel: np.ndarray, sample, kit_keypoints, cfg, method: str) -> Prediction:
    """The network's outputs for one view (numpy: ``seg`` (N, 3) logits, ``kpof``/``akpof``
    (N, K, 3) normalised offsets) -> a Prediction with votes, modes, inliers and poses."""
    logits = out["seg"].astype(np.float64)
    prob = np.exp(logits - logits.max(axis=1, keepdims=True))
    prob /= prob.sum(axis=1, keepdims=True)
    role = prob.argmax(axis=1).astype(np.uint8)
    kit = sample.kit
    d = kit.parts[sample.target].diameter_m
    model_kp = kit_keypoints.points[sample.target]
    bandwidth = cfg.bandwidth_fraction * d
    pred = Prediction(sample_id=sample.id, method=method, T_cam_target=None, T_cam_assembled=None, pixel=pixel,
                      role=role, role_prob=prob.astype(np.float32), xyz=xyz)
    reasons = []
    for role_id, head, what in ((ROLE_TARGET, "kpof", "target"), (ROLE_BASE, "akpof", "base")):
        voters = np.flatnonzero(role == role_id)
        if voters.size < cfg.min_role_points:
            reasons.append(f"too few {what} points ({voters.size} < {cfg.min_role_points})")
            continue
        votes = xyz[voters, None, :].astype(np.float64) - out[head][voters].astype(np.float64) * d
        T, res = pose_from_votes(model_kp, votes, bandwidth)
        if what == "target" and T is not None and "twist" in out:
            T = _turn_by_twist_code(T, out["twist"][voters], kit.parts[sample.target], cfg, pred.info)
        if what == "target":
            pred.votes_target_cam, pred.voters_target, pred.inliers_target = votes, voters, res.inliers
            pred.keypoints_target_cam, pred.T_cam_target = res.keypoints, T
        else:
            pred.votes_assembled_cam, pred.voters_assembled, pred.inliers_assembled = votes, voters, res.inliers
            pred.keypoints_assembled_cam, pred.T_cam_assembled = res.keypoints, T
        if T is None:
            reasons.append(f"{what} voting found {int(res.converged.sum())} of {len(model_kp)} keypoints (< 3)")
    pred.info["bandwidth_m"] = bandwidth
    pred.info["model_keypoints_m"] = model_kp.tolist()  # what the viewer's refit must fit (the checkpoint's)
    if reasons:
        pred.failure = "; ".join(reasons)
    return pred


def _turn_by_twist_code(T_cam_target: np.ndarray, codes: np.ndarray, part, cfg, info: dict) -> np.ndarray:
    """The keypoint pose turned about the target's axis to the twist its points vote for: the mean
    of their (cos n phi, sin n phi), used where it is long enough (the points agree)."""
    from pvra_viz.models.twist import apply_twist, twist_symmetry

    if twist_symmetry(part) is None:
        return T_cam_target
    mean = codes.astype(np.float64).mean(axis=0)
    resultant = float(np.linalg.norm(mean))
    if resultant < cfg.twist_min_resultant:
        info["twist"] = {"applied": False, "resultant": resultant,
                         "reason": f"the points disagree (resultant {resultant:.2f} < {cfg.twist_min_resultant})"}
        return T_cam_target
    T, twist_info = apply_twist(part, T_cam_target, mean)
    info["twist"] = {**twist_info, "resultant": resultant, "code": mean.tolist()}
    return T


class PvraPredictor:
    """A trained PVRA checkpoint as a :class:`~pvra_viz.predictors.Predictor`."""

    def __init__(self, checkpoint, name: str = "pvra", device: str | None = None, seed: int = 0):
        import torch

        from pvra_viz.models.checkpoint import Checkpoint, load_checkpoint, load_state_checked
        from pvra_viz.models.config import ModelConfig
        from pvra_viz.models.network import PvraNet
        from pvra_viz.models.targets import KitKeypoints

        device = device or _DEVICE[0]
        ck = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint, map_location=device)
        where = str(ck.path or "checkpoint")
        self.checkpoint = ck
        self.name = name
        self.device = torch.device(device)
        try:
            self.cfg = ModelConfig.from_dict(ck.config["model"])
        except (TypeError, ValueError) as e:
            from pvra_viz.models.checkpoint import CheckpointError

            raise CheckpointError(f"{where}: config 'model' is not a model config: {e}") from e
        self.keypoints = KitKeypoints.from_config(ck.config["keypoints"])
        self.kit_config = ck.config["kit"]
        self.net = PvraNet(self.cfg)
        load_state_checked(self.net, ck.model_state, where)
        self.net.to(self.device).eval()
        self.seed = seed
        self._checked_kits: dict[int, str | None] = {}

    @classmethod
    def from_checkpoint(cls, path: str | Path, name: str = "pvra", device: str = "cpu") -> "PvraPredictor":
        return cls(path, name=name, device=device)

    def _kit_problem(self, kit) -> str | None:
        from pvra_viz.models.checkpoint import CheckpointError, check_kit

        key = id(kit)
        if key not in self._checked_kits:
            try:
                check_kit(self.checkpoint.config, kit, str(self.checkpoint.path or "checkpoint"))
                self._checked_kits[key] = None
            except CheckpointError as e:
                self._checked_kits[key] = str(e)
        return self._checked_kits[key]

    def check_kit(self, kit) -> None:
        """CheckpointError if this checkpoint was not trained on ``kit``."""
        from pvra_viz.models.checkpoint import check_kit

        check_kit(self.checkpoint.config, kit, str(self.checkpoint.path or "checkpoint"))

    def run_network(self, inputs: list) -> list[dict]:
        """The network on a batch of :class:`~pvra_viz.models.preprocess.NetInput` -> per view
        numpy outputs."""
        import torch

        with torch.inference_mode():
            t = {k: torch.from_numpy(np.stack([getattr(x, k) for x in inputs])).to(self.device)
                 for k in ("xyz", "features", "uv", "image")}
            step = torch.tensor([x.step for x in inputs], dtype=torch.long, device=self.device)
            out = self.net(t["xyz"], t["features"], t["uv"], t["image"], step)
            return [{k: v[i].float().cpu().numpy() for k, v in out.items()} for i in range(len(inputs))]

    def _inputs(self, sample):
        """(NetInput, its candidates) of a sample, or the failed Prediction that says why not."""
        from pvra_viz.models import preprocess

        problem = self._kit_problem(sample.kit)
        if problem:
            return failed(sample, self.name, problem)
        if sample.target not in self.keypoints.points:
            return failed(sample, self.name, f"the checkpoint has no keypoints for {sample.target!r}")
        c = preprocess.candidates(sample.rgb, sample.depth_m, sample.K, self.cfg, seed=self.seed)
        if len(c) == 0:
            return failed(sample, self.name, "no depth in the image")
        idx = preprocess.draw(c, self.cfg.n_points, np.random.default_rng(self.seed))
        return preprocess.net_input(c, idx, sample.step, self.cfg.image_scale), c

    def predict(self, sample) -> Prediction:
        return self.predict_batch([sample])[0]

    def predict_batch(self, samples: list) -> list[Prediction]:
        """The predictions of several samples, the network run once on all of them (a batch: what a
        GPU needs to be busy). Each pose is the one :meth:`predict` gives alone, within float
        tolerance (batch norm uses its running statistics; every other layer is per view).
        ``time_s`` of each: its own preprocessing and voting, and its share of the network's time."""
        times, inputs, out_of = [], [], {}
        preds: list[Prediction | None] = []
        for s in samples:
            t0 = time.perf_counter()
            got = self._inputs(s)
            times.append(time.perf_counter() - t0)
            if isinstance(got, Prediction):
                preds.append(got)
                continue
            out_of[len(preds)] = len(inputs)
            inputs.append(got)
            preds.append(None)
        if inputs:
            t1 = time.perf_counter()
            outs = self.run_network([x for x, _ in inputs])
            network_s = (time.perf_counter() - t1) / len(inputs)
            for i, j in out_of.items():
                (x, c), t2 = inputs[j], time.perf_counter()
                pred = decode(outs[j], x.xyz, x.pixel, samples[i], self.keypoints, self.cfg, self.name)
                voting_s = time.perf_counter() - t2
                pred.time_s = times[i] + network_s + voting_s
                pred.info.update(preprocess_s=times[i], network_s=network_s, voting_s=voting_s, n_off_plane=c.n_off,
                                 batch=len(inputs))
                preds[i] = pred
        return preds
