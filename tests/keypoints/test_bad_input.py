"""Bad keypoint files and drafts: a message naming the file and the field, never a traceback;
K bounded (1..256) at every door, and nothing that fails the bound is stored."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from pvra_viz.cli import main
from pvra_viz.io import UnsafePathError, check_name
from pvra_viz.keypoints import files
from pvra_viz.keypoints.annotation import KeypointEditError
from pvra_viz.keypoints.limits import K_MAX
from pvra_viz.keypoints.store import KeypointStore
from pvra_viz.keypoints.upload import read_upload
from pvra_viz.kits.demo import demo_kit

PART = "cover"


def _export(demo, root):
    store = KeypointStore(root)
    store.export(demo, PART)
    (root / "demo" / PART / files.DRAFT_NAME).unlink()  # the next store reads the export
    return root / "demo" / PART / files.JSON_NAME


@pytest.mark.parametrize("field,value,expected", [
    ("mesh", None, "field 'mesh' must be an object"),
    ("files", [], "field 'files' must be an object"),
    ("k", "missing", "field 'k' is missing"),
    ("version", "abc", "field 'version' must be a whole number"),
    ("surface", "face", "field 'keypoints[0].surface' must be an object"),
    ("k", 100_000, "field 'k': K = 100000 is out of bounds"),
])
def test_a_malformed_keypoints_json_is_a_message_naming_file_and_field(demo, tmp_path, field, value, expected):
    path = _export(demo, tmp_path)
    meta = json.loads(path.read_text())
    if field == "surface":
        meta["keypoints"][0]["surface"] = value
    elif value == "missing":
        del meta[field]
    else:
        meta[field] = value
    path.write_text(json.dumps(meta))
    with pytest.raises(files.KeypointFileError) as e:
        files.read_export(path.parent, demo.parts[PART])
    assert str(path) in str(e.value) and expected in str(e.value)
    # The app opens the part anyway (fresh FPS keypoints) and says why, naming the file.
    store = KeypointStore(tmp_path)
    assert store.get(demo, PART).state.k == 8
    assert any(str(path) in n and expected in n for n in store.notes("demo", PART))
    # Import says the same and changes nothing.
    before = store.get(demo, PART).state
    with pytest.raises(files.KeypointFileError, match="field"):
        store.import_folder(demo, PART)
    assert store.get(demo, PART).state == before


def test_a_bad_method_is_a_warning_naming_file_and_field(demo, tmp_path):
    path = _export(demo, tmp_path)
    meta = json.loads(path.read_text())
    meta["method"] = [1]
    path.write_text(json.dumps(meta))
    imported = files.read_export(path.parent, demo.parts[PART])
    assert any(str(path) in w and "field 'method'" in w for w in imported.warnings)


@pytest.mark.parametrize("content,expected", [
    ("[]", "a draft must be an object"),
    ('{"format": "pvra-viz-keypoints-draft", "version": "abc", "state": {}}', "field 'version' must be 1"),
    ('{"format": "pvra-viz-keypoints-draft", "version": 1, "state": {"keypoints": []}}', "field 'state' holds no keypoints"),
    ('{"format": "pvra-viz-keypoints-draft", "version": 1, "state": {"keypoints": [{"uid": 0, "position": [0, "x", 0]}]}}',
     "field 'state': field 'keypoints[0]': keypoint position must be 3 finite numbers"),
    ("{ not json", "Expecting property name"),
    ('{"format": "pvra-viz-keypoints-draft", "version": 1, "state": {"keypoints": [{"uid": 0, "position": [0, 0, 0], '
     '"face": 99999999}]}}', "field 'state.keypoints[0].face': 99999999 is not a face of the mesh"),
])
def test_a_bad_draft_is_moved_aside_and_the_part_still_opens(demo, tmp_path, content, expected):
    folder = tmp_path / "demo" / PART
    folder.mkdir(parents=True)
    (folder / files.DRAFT_NAME).write_text(content)
    store = KeypointStore(tmp_path)
    ann = store.get(demo, PART)
    assert ann.state.k == 8  # opened without it
    aside = list(folder.glob("keypoints.draft.unreadable-*.json"))
    assert len(aside) == 1 and aside[0].read_text() == content  # kept as it was, never deleted
    note = next(n for n in store.notes("demo", PART) if "could not be read" in n)
    assert str(folder / files.DRAFT_NAME) in note and expected in note and aside[0].name in note
    # Editing works and writes a fresh draft; the moved one stays.
    store.edit(demo, PART, lambda a: a.set_fixed(a.state.keypoints[0].uid, True))
    assert (folder / files.DRAFT_NAME).is_file() and aside[0].read_text() == content


def test_k_over_the_bound_is_refused_at_every_door_and_nothing_is_stored(demo, tmp_path, capsys):
    part = demo.parts[PART]
    rows = "".join("0.001 0.002 0.003\n" for _ in range(K_MAX + 1))
    # Import of a plain PVN3D folder.
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "farthest.txt").write_text(rows)
    with pytest.raises(files.KeypointFileError, match=f"257 keypoints is out of bounds.*1 to {K_MAX}") as e:
        files.read_export(plain, part)
    assert str(plain / "farthest.txt") in str(e.value)
    # 100,000 rows: refused before it is read whole (from disk) or parsed (in an upload).
    (plain / "farthest.txt").write_text("0.001 0.002 0.003\n" * 100_000)
    with pytest.raises(files.KeypointFileError, match="larger than 1024 KiB: not a keypoint file"):
        files.read_export(plain, part)
    with pytest.raises(files.KeypointFileError, match="too large for a keypoint file"):
        files.read_export_bytes("up.zip:demo/cover", {"farthest.txt": b"0 0 0\n" * 100_000}, part)
    # Upload: refused, and no draft is written (a draft would bring it back after each restart).
    root = tmp_path / "annotations"
    store = KeypointStore(root)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(f"demo/{PART}/farthest.txt", rows)
    with pytest.raises(files.KeypointFileError, match="out of bounds"):
        store.import_upload(demo, read_upload("big.zip", buf.getvalue(), demo, None))
    assert not list(root.rglob("*.json"))
    # A draft with too many keypoints (written by hand or an older version): moved aside.
    folder = root / "demo" / PART
    folder.mkdir(parents=True, exist_ok=True)
    kps = [{"uid": i, "position": [0.001, 0.0, 0.001 * i]} for i in range(K_MAX + 1)]
    (folder / files.DRAFT_NAME).write_text(json.dumps({"format": "pvra-viz-keypoints-draft", "version": 1,
                                                       "state": {"keypoints": kps}}))
    fresh = KeypointStore(root)
    assert fresh.get(demo_kit(), PART).state.k == 8
    assert any("257 keypoints is out of bounds" in n for n in fresh.notes("demo", PART))
    # The editor: FPS with K = 257 and an Add past 256 are refused; the state is unchanged.
    ann = fresh.get(demo, PART)
    before = ann.state
    with pytest.raises(KeypointEditError, match="K = 257 is out of bounds"):
        fresh.edit(demo, PART, lambda a: a.rerun_fps("all", k=K_MAX + 1))
    fresh.edit(demo, PART, lambda a: a.rerun_fps("all", k=K_MAX))
    assert fresh.get(demo, PART).state.k == K_MAX
    with pytest.raises(KeypointEditError, match="the most pvra-viz allows"):
        fresh.edit(demo, PART, lambda a: a.add())
    assert fresh.get(demo, PART).state.k == K_MAX and before.k == 8
    # The command line.
    assert main(["keypoints", "--kit", "demo", "--k", "257", "--out", str(tmp_path / "cli")]) == 2
    assert "--k: K = 257 is out of bounds" in capsys.readouterr().err
    assert not (tmp_path / "cli").exists()


def test_a_checkpoint_whose_config_has_k_out_of_bounds_is_refused_naming_the_field(tmp_path):
    from pvra_viz.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    def save(name: str, k, k_model) -> object:
        config = {"model": {"k_keypoints": k_model}, "kit": {"name": "demo", "order": []},
                  "keypoints": {"k": k, "points": {}}}
        return save_checkpoint(tmp_path / name, epoch=0, it=0, best_prec=0.0, model_state={},
                               optimizer_state=None, config=config)

    assert load_checkpoint(save("ok.pth.tar", 8, 8)).config["keypoints"]["k"] == 8
    for name, k, k_model, field in (("a.pth.tar", 100_000, 8, "keypoints.k"), ("b.pth.tar", 8, 0, "model.k_keypoints"),
                                    ("c.pth.tar", "8", 8, "keypoints.k")):
        path = save(name, k, k_model)
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        assert str(path) in str(e.value) and f"field '{field}'" in str(e.value)


def test_check_name_refuses_a_trailing_newline(demo, tmp_path):
    assert check_name("cover") == "cover"
    for bad in ("cover\n", "cover\n\n", "demo\ncover"):
        with pytest.raises(UnsafePathError):
            check_name(bad)
        with pytest.raises(UnsafePathError):
            files.annotation_dir(tmp_path, "demo", bad)
    np.testing.assert_array_equal(files.annotation_dir(tmp_path, "demo", "cover").parts[-2:], ("demo", "cover"))
