"""Checkpoint files: PVN3D's dict plus a ``config`` that rebuilds and checks the network.

``{"epoch", "it", "best_prec", "model_state", "optimizer_state", "config"}`` with plain types
and tensors only, so :func:`load_checkpoint` reads it with ``torch.load(weights_only=True)``: a
pickle that would need code to load is refused and nothing in it runs. ``config`` holds the
model config (preset and every size), the kit's name and part order, each part's keypoints
with the sha256 of the keypoint file and the mesh they came from, the offset normalisation,
a summary of the training data and the project's version.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "pvra-viz-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("epoch", "it", "best_prec", "model_state", "config")


class CheckpointError(ValueError):
    """A file that is not a usable PVRA checkpoint; the message names the file and why."""


@dataclass
class Checkpoint:
    path: Path | None
    epoch: int
    it: int
    best_prec: float
    model_state: dict
    optimizer_state: dict | None
    config: dict


def save_checkpoint(path: str | Path, *, epoch: int, it: int, best_prec: float, model_state: dict,
                    optimizer_state: dict | None, config: dict) -> Path:
    """Write atomically (a crash mid-write never leaves a truncated checkpoint)."""
    import torch

    from pvra_viz.io import atomic_write_bytes

    payload = {"epoch": int(epoch), "it": int(it), "best_prec": float(best_prec),
               "model_state": {k: v.detach().cpu() for k, v in model_state.items()},
               "optimizer_state": optimizer_state, "config": {**config, "format": FORMAT, "format_version": FORMAT_VERSION}}
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Checkpoint:
    """Read a checkpoint safely; CheckpointError naming the file for anything that is not one."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: refused: this pickle needs code to load (weights_only=True refuses it; "
                              f"nothing in it was run): {str(e).splitlines()[0][:300]}") from e
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as e:
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or not a torch file): "
                              f"{str(e).splitlines()[0][:300]}") from e
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: not a checkpoint: expected a dict with {', '.join(REQUIRED_KEYS)}, "
                              f"got {type(data).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise CheckpointError(f"{path}: not a PVRA checkpoint: missing {', '.join(missing)} "
                              f"(has {', '.join(map(str, data)) or 'nothing'})")
    config = data["config"]
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise CheckpointError(f"{path}: 'config' is not a pvra-viz checkpoint config (field 'format' must be {FORMAT!r})")
    if not isinstance(config.get("format_version"), int) or config["format_version"] > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {config.get('format_version')!r} is not one this "
                              f"pvra-viz reads (1 to {FORMAT_VERSION})")
    for key in ("model", "kit", "keypoints"):
        if key not in config:
            raise CheckpointError(f"{path}: config has no {key!r}")
    _check_config_k(config, path)
    _check_field_types(data, path)
    return Checkpoint(path, int(data["epoch"]), int(data["it"]), float(data["best_prec"]), data["model_state"],
                      data.get("optimizer_state"), config)


def _check_config_k(config: dict, path: Path) -> None:
    """K (keypoints per part) in the config within the bound every other door applies (1..256)."""
    from pvra_viz.keypoints.limits import KeypointCountError, check_k

    for field, holder, key in (("keypoints.k", config.get("keypoints"), "k"),
                               ("model.k_keypoints", config.get("model"), "k_keypoints")):
        if not isinstance(holder, dict):
            raise CheckpointError(f"{path}: config field '{field.split('.')[0]}' must be an object, got {holder!r}"[:300])
        if key in holder or field == "keypoints.k":
            try:
                check_k(holder.get(key), f"{path}: config field '{field}'")
            except KeypointCountError as e:
                raise CheckpointError(str(e)) from None


def _check_field_types(data: dict, path: Path) -> None:
    """CheckpointError naming the file and field for a value of the wrong type (a traceback later otherwise)."""
    def bad(field: str, expected: str, value) -> CheckpointError:
        return CheckpointError(f"{path}: field '{field}' must be {expected}, got {value!r}"[:300])

    def count(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    for key in ("epoch", "it"):
        if not count(data[key]):
            raise bad(key, "a non-negative integer", data[key])
    if isinstance(data["best_prec"], bool) or not isinstance(data["best_prec"], (int, float)):
        raise bad("best_prec", "a number", data["best_prec"])
    if not isinstance(data["model_state"], dict):
        raise bad("model_state", "a dict of tensors", type(data["model_state"]).__name__)
    if data.get("optimizer_state") is not None and not isinstance(data["optimizer_state"], dict):
        raise bad("optimizer_state", "a dict or None", type(data["optimizer_state"]).__name__)
    config = data["config"]
    kit = config["kit"]
    if not isinstance(kit, dict):
        raise bad("config.kit", "an object with 'name' and 'order'", kit)
    if not isinstance(kit.get("name"), str):
        raise bad("config.kit.name", "a string", kit.get("name"))
    order = kit.get("order")
    if not isinstance(order, list) or not all(isinstance(n, str) for n in order):
        raise bad("config.kit.order", "a list of part names", order)
    for key in ("model", "keypoints"):
        if not isinstance(config[key], dict):
            raise bad(f"config.{key}", "an object", config[key])


def load_state_checked(model, state: dict, where: str) -> None:
    """``model.load_state_dict(state)`` with an error that lists missing and unexpected keys and
    shapes that differ (torch's own message is one long line)."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: file {tuple(state[k].shape)}, network {tuple(own[k].shape)}"
              for k in sorted(set(own) & set(state)) if tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {', '.join(missing[:12])}{' ...' if len(missing) > 12 else ''}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {', '.join(unexpected[:12])}"
                         f"{' ...' if len(unexpected) > 12 else ''}")
        if shapes:
            parts.append(f"shapes that differ ({len(shapes)}): {'; '.join(shapes[:6])}")
        raise CheckpointError(f"{where}: the weights do not fit the network its config describes: " + "; ".join(parts))
    model.load_state_dict(state)


def check_kit(config: dict, kit, where: str, keypoints=None) -> list[str]:
    """CheckpointError when ``kit`` is not the kit the checkpoint was trained on (name, part
    order); warnings (returned) when a part's mesh or keypoints differ from the training ones."""
    ck = config["kit"]
    if ck.get("name") != kit.name or list(ck.get("order", [])) != list(kit.order):
        raise CheckpointError(f"{where}: trained on kit {ck.get('name')!r} with parts {ck.get('order')}, "
                              f"not on kit {kit.name!r} ({kit.order})")
    notes = []
    mesh = config["keypoints"].get("mesh_sha256", {})
    for name in kit.order:
        if mesh.get(name) and mesh[name] != kit.parts[name].mesh_sha256:
            notes.append(f"{where}: the mesh of {name!r} differs from the one its keypoints were made on")
    if keypoints is not None:
        for name, pts in keypoints.points.items():
            theirs = np.asarray(config["keypoints"]["points"].get(name, []))
            if theirs.shape != pts.shape or not np.allclose(theirs, pts, atol=1e-9):
                raise CheckpointError(f"{where}: the keypoints of {name!r} differ from those it was trained with")
    return notes
