"""PVN3D keypoint files + keypoints.json: what lands on disk, reading it back, safety."""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from pvra_viz.kits.spec import geometry_sha256
import pytest

from pvra_viz.io import UnsafePathError
from pvra_viz.keypoints import files
from pvra_viz.keypoints.annotation import initial_annotation
from pvra_viz.keypoints.fps import FPSSettings
from pvra_viz.keypoints.surface import MeshSurface

ROOT = Path(__file__).resolve().parents[2]


def _edited(kit_name, part):
    """An annotation with every kind of keypoint: FPS, a click, a typed point, a fixed one."""
    ann = initial_annotation(kit_name, part, 8, FPSSettings(seed=3, n_samples=20_000))
    kps = ann.state.keypoints
    c = (part.bbox_min + part.bbox_max) / 2
    v = np.asarray(part.mesh.vertices)[np.argmax(np.asarray(part.mesh.vertices)[:, 0])]
    hit = ann.surface.cast_ray(v + np.array([0.5, 0.0, 0.0]), [-1, 0, 0])
    ann.move_to_surface(kps[1].uid, hit)
    ann.set_fixed(kps[2].uid, True)
    ann.set_position(kps[3].uid, ann.surface.closest_point(c + 0.004).point)
    return ann


def test_export_writes_pvn3d_files_that_numpy_reads_in_metres_on_the_mesh(nema17, tmp_path):
    for name, part in nema17.parts.items():
        ann = _edited(nema17.name, part)
        paths = files.write_export(tmp_path, nema17.name, part, ann.state, "m")
        folder = tmp_path / "nema17_reducer" / name
        assert sorted(p.name for p in paths) == sorted(
            ["farthest.txt", "farthest_8.txt", "corners.txt", "center.txt", "radius.txt", "keypoints.json"])
        assert {p.parent for p in paths} == {folder}
        kp = np.loadtxt(folder / "farthest.txt")
        assert kp.shape == (8, 3)
        np.testing.assert_array_equal(kp, np.loadtxt(folder / "farthest_8.txt"))
        # Metres, in the part frame, on the surface within 0.01 mm (the real Nema17 meshes).
        assert MeshSurface(part.mesh).distance(kp).max() < 1e-5, name
        assert np.all(kp >= part.bbox_min - 1e-9) and np.all(kp <= part.bbox_max + 1e-9)
        corners = np.loadtxt(folder / "corners.txt")
        assert corners.shape == (8, 3)
        for i in range(8):  # index = 4*bx + 2*by + bz
            bits = [(i >> 2) & 1, (i >> 1) & 1, i & 1]
            np.testing.assert_array_equal(corners[i], np.where(bits, part.bbox_max, part.bbox_min))
        np.testing.assert_allclose(np.loadtxt(folder / "center.txt"), (part.bbox_min + part.bbox_max) / 2, atol=1e-15)
        radius = float(np.loadtxt(folder / "radius.txt"))
        assert abs(radius - np.linalg.norm(part.bbox_max - part.bbox_min) / 2) < 1e-15
        meta = json.loads((folder / "keypoints.json").read_text())
        assert meta["kit"] == "nema17_reducer" and meta["part"] == name and meta["k"] == 8
        assert meta["mesh"] == {"file": f"{name}.ply", "units": "m",
                                "geometry_sha256": geometry_sha256(part.mesh)}
        assert meta["method"] == {"algorithm": "fps", "source": "surface", "n_samples": 20000, "seed": 3, "init_center": False}
        assert [k["origin"] for k in meta["keypoints"]] == ["fps", "manual", "fps", "manual", "fps", "fps", "fps", "fps"]
        assert [k["fixed"] for k in meta["keypoints"]][:4] == [False, True, True, True]
        s = MeshSurface(part.mesh)
        for k, p in zip(meta["keypoints"], kp):
            loc = k["surface"]
            np.testing.assert_allclose(s.point_at(loc["face"], np.array(loc["barycentric"])), p, atol=1e-12)


def test_round_trip_is_lossless(nema17, tmp_path):
    part = nema17.parts["housing"]
    ann = _edited(nema17.name, part)
    files.write_export(tmp_path, nema17.name, part, ann.state)
    back = files.read_export(tmp_path / nema17.name / "housing", part)
    assert back.warnings == []
    assert back.state.settings == ann.state.settings
    for a, b in zip(ann.state.keypoints, back.state.keypoints, strict=True):
        assert a.position == b.position  # bit for bit
        assert (a.origin, a.fixed, a.face, a.barycentric) == (b.origin, b.fixed, b.face, b.barycentric)
    # Exporting what was read gives the same bytes.
    again = files.export_files(nema17.name, part, back.state)
    for name, data in again.items():
        assert (tmp_path / nema17.name / "housing" / name).read_bytes() == data, name


def test_k_other_than_8_writes_only_farthest_k(demo, tmp_path):
    part = demo.parts["cover"]
    ann = initial_annotation("demo", part, 12)
    names = [p.name for p in files.write_export(tmp_path, "demo", part, ann.state)]
    assert "farthest_12.txt" in names and "farthest.txt" not in names
    assert np.loadtxt(tmp_path / "demo/cover/farthest_12.txt").shape == (12, 3)
    assert files.read_export(tmp_path / "demo/cover", part).state.k == 12


def test_plain_pvn3d_folder_imports_and_warns_about_units_and_changed_meshes(demo, nema17, tmp_path):
    part = nema17.parts["carrier"]
    pts = initial_annotation("x", part).state.points
    plain = tmp_path / "pvn3d"
    plain.mkdir()
    np.savetxt(plain / "farthest.txt", pts)
    np.savetxt(plain / "farthest12.txt", np.zeros((12, 3)))  # upstream naming, another K
    imp = files.read_export(plain, part)
    assert imp.meta is None and imp.state.k == 8
    assert all(kp.origin == "imported" for kp in imp.state.keypoints)
    np.testing.assert_allclose(imp.state.points, pts, atol=1e-15)
    assert any("several keypoint files" in w and "farthest12.txt" in w for w in imp.warnings)
    assert files.read_export(plain, part, k=12).state.k == 12

    np.savetxt(plain / "farthest.txt", pts * 1000)  # millimetres by mistake
    imp = files.read_export(plain, part)
    assert any("not on the surface" in w and "millimetres" in w for w in imp.warnings)

    # Keypoints made on another mesh: the sha256 in keypoints.json no longer matches.
    other = demo.parts["carrier"]
    files.write_export(tmp_path, "demo", other, initial_annotation("demo", other).state)
    imp = files.read_export(tmp_path / "demo" / "carrier", part)
    assert any("has changed since these keypoints were made" in w for w in imp.warnings)


def _kit_from_a_ply_file(demo, tmp_path):
    """A one-step kit whose parts are read from PLY files (the demo kit has no mesh files)."""
    from pvra_viz.kits.catalog import load_kit

    (tmp_path / "meshes").mkdir()
    for name in ("housing", "cover"):
        demo.parts[name].mesh.export(tmp_path / "meshes" / f"{name}.ply")
    spec = {"name": "plies", "units": "m", "order": ["housing", "cover"],
            "parts": [{"name": n, "mesh": f"meshes/{n}.ply"} for n in ("housing", "cover")],
            "assembled": {"cover": {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 20]}}}
    (tmp_path / "kit.json").write_text(json.dumps(spec))
    return load_kit(tmp_path / "kit.json")


def test_keypoints_json_names_the_mesh_hash_geometry_sha256_not_a_file_hash(demo, tmp_path):
    kit = _kit_from_a_ply_file(demo, tmp_path)
    part = kit.parts["cover"]
    files.write_export(tmp_path / "out", kit.name, part, initial_annotation(kit.name, part).state)
    mesh = json.loads((tmp_path / "out" / "plies" / "cover" / "keypoints.json").read_text())["mesh"]
    assert set(mesh) == {"file", "geometry_sha256", "units"}  # the old name is no longer written
    assert mesh["file"] == "cover.ply"
    assert mesh["geometry_sha256"] == geometry_sha256(part.mesh) == part.mesh_sha256
    file_sha256 = hashlib.sha256((tmp_path / "meshes" / "cover.ply").read_bytes()).hexdigest()  # `sha256sum cover.ply`
    assert mesh["geometry_sha256"] != file_sha256


def _as_old_file(folder: Path) -> None:
    """Rewrite keypoints.json as files written before the rename: mesh.sha256, same hash."""
    path = folder / "keypoints.json"
    meta = json.loads(path.read_text())
    meta["mesh"] = {"file": meta["mesh"]["file"], "sha256": meta["mesh"]["geometry_sha256"], "units": meta["mesh"]["units"]}
    path.write_text(json.dumps(meta, indent=1))


def test_an_old_keypoints_json_with_mesh_sha256_still_reads_and_still_notices_a_changed_mesh(demo, tmp_path):
    kit = _kit_from_a_ply_file(demo, tmp_path)
    part = kit.parts["housing"]
    files.write_export(tmp_path / "out", kit.name, part, initial_annotation(kit.name, part).state)
    folder = tmp_path / "out" / "plies" / "housing"
    _as_old_file(folder)
    old = files.read_export(folder, part)
    assert old.warnings == [] and old.state.k == 8
    assert old.mesh_sha256 == part.mesh_sha256  # read from the old name
    # The same folder read for another mesh: the old field still tells it changed.
    other = demo.parts["carrier"]
    stale = files.read_export(folder, other)
    assert any("has changed since these keypoints were made" in w for w in stale.warnings), stale.warnings
    # A malformed old field is still a message naming it.
    meta = json.loads((folder / "keypoints.json").read_text())
    meta["mesh"]["sha256"] = 42
    (folder / "keypoints.json").write_text(json.dumps(meta))
    with pytest.raises(files.KeypointFileError, match=r"field 'mesh\.sha256' must be a string or null"):
        files.read_export(folder, part)


def test_training_reads_the_mesh_hash_under_either_name(demo, tmp_path):
    """What a checkpoint records as the mesh its keypoints were made on (checked when it loads)."""
    import shutil

    from pvra_viz.models.targets import load_kit_keypoints

    shutil.copytree(ROOT / "annotations" / "demo", tmp_path / "demo")
    _as_old_file(tmp_path / "demo" / "cover")
    kps = load_kit_keypoints(demo, tmp_path, 8)
    assert kps.mesh_sha256 == {name: part.mesh_sha256 for name, part in demo.parts.items()}


def test_the_committed_demo_keypoints_use_the_new_name(demo):
    for name, part in demo.parts.items():
        mesh = json.loads((ROOT / "annotations" / "demo" / name / "keypoints.json").read_text())["mesh"]
        assert mesh.get("geometry_sha256") == part.mesh_sha256 and "sha256" not in mesh, name


def test_hand_edited_text_file_wins_and_is_reported(demo, tmp_path):
    part = demo.parts["sun_gear"]
    ann = initial_annotation("demo", part)
    files.write_export(tmp_path, "demo", part, ann.state)
    folder = tmp_path / "demo" / "sun_gear"
    pts = np.loadtxt(folder / "farthest.txt")
    pts[0] += 0.001
    np.savetxt(folder / "farthest.txt", pts)
    imp = files.read_export(folder, part)
    assert any("differs from keypoints.json" in w for w in imp.warnings)
    np.testing.assert_allclose(imp.state.points, pts)


@pytest.mark.parametrize("kit_name,part_name", [
    ("../evil", "cover"), ("demo", "../../evil"), ("demo", "a/b"), ("/tmp", "evil"), ("..", "x"), ("demo", ".."),
    ("demo", ""), ("demo", ".hidden"), ("de\\mo", "x"),
])
def test_names_cannot_write_outside_the_annotations_folder(demo, tmp_path, kit_name, part_name):
    root = tmp_path / "annotations"
    root.mkdir()
    part = demo.parts["cover"]
    part_renamed = type(part)(part_name, part.mesh)
    ann = initial_annotation("demo", part)
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    with pytest.raises(UnsafePathError):
        files.write_export(root, kit_name, part_renamed, ann.state)
    with pytest.raises(UnsafePathError):
        files.zip_bytes([(kit_name, part_name, {"farthest.txt": b"0 0 0\n"})])
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before


_CRASH = r"""
import os, stat, sys
sys.path.insert(0, {root!r})
from pvra_viz.keypoints import files
from pvra_viz.keypoints.annotation import initial_annotation
from pvra_viz.keypoints.fps import FPSSettings
from pvra_viz.kits.demo import demo_kit
part = demo_kit().parts["cover"]
state = initial_annotation("demo", part, 8, FPSSettings(seed=99)).state
calls = [0]
real_fsync = os.fsync
def dying_fsync(fd):
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        return real_fsync(fd)  # the folder's fsync after a rename: count only the files' writes
    calls[0] += 1
    if calls[0] == {crash_at}:
        os.write(fd, b"garbage")  # half a line more, then the process dies before the rename
        os._exit(137)
    real_fsync(fd)
os.fsync = dying_fsync
files.write_export({out!r}, "demo", part, state)
"""


@pytest.mark.parametrize("crash_at", [1, 6])
def test_a_crash_during_export_leaves_the_old_files_readable(demo, tmp_path, crash_at):
    part = demo.parts["cover"]
    old = initial_annotation("demo", part).state
    files.write_export(tmp_path, "demo", part, old)
    folder = tmp_path / "demo" / "cover"
    old_bytes = {p.name: p.read_bytes() for p in folder.iterdir()}
    code = _CRASH.format(root=str(ROOT), out=str(tmp_path), crash_at=crash_at)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert r.returncode == 137, r.stderr.decode()
    # Every file is the old one or a complete new one; the one being written is the old one.
    order = list(files.export_files("demo", part, old))
    new = files.export_files("demo", part, initial_annotation("demo", part, 8, FPSSettings(seed=99)).state)
    for i, name in enumerate(order):
        data = (folder / name).read_bytes()
        if i < crash_at - 1:
            assert data == new[name], name
        else:
            assert data == old_bytes[name], name
    # Reading back gives whole keypoints; a half-new set is reported, never silently mixed.
    imp = files.read_export(folder, part)
    if crash_at == 1:
        np.testing.assert_array_equal(imp.state.points, old.points)
        assert imp.warnings == []
    else:
        np.testing.assert_array_equal(imp.state.points, np.loadtxt(folder / "farthest.txt"))
        assert any("differs from keypoints.json" in w and "interrupted" in w for w in imp.warnings)


def test_zip_holds_the_same_files(demo):
    part = demo.parts["carrier"]
    exported = files.export_files("demo", part, initial_annotation("demo", part).state)
    with zipfile.ZipFile(io.BytesIO(files.zip_bytes([("demo", "carrier", exported)]))) as zf:
        assert sorted(zf.namelist()) == sorted(f"demo/carrier/{n}" for n in exported)
        for n, data in exported.items():
            assert zf.read(f"demo/carrier/{n}") == data
    assert os.path.sep not in "".join(exported)


def test_an_export_keeps_a_hand_edited_file_it_rewrites(demo, tmp_path):
    """farthest.txt edited by hand, then exported again at the same K: the edit is kept beside it
    and said, the export's keypoints written in its place; an untouched file is just rewritten."""
    part = demo.parts["sun_gear"]
    ann = initial_annotation("demo", part)
    files.write_export(tmp_path, "demo", part, ann.state)
    folder = tmp_path / "demo" / "sun_gear"
    edited = (folder / "farthest.txt").read_text().replace("0.", "0.0", 1)
    (folder / "farthest.txt").write_text(edited)
    notes: list[str] = []
    files.write_export(tmp_path, "demo", part, ann.state, notes=notes)
    kept = list(folder.glob("farthest.txt.edited-*"))
    assert len(kept) == 1 and kept[0].read_text() == edited
    assert any("changed by hand" in n and kept[0].name in n for n in notes), notes
    assert (folder / "farthest.txt").read_text() != edited
    notes.clear()
    files.write_export(tmp_path, "demo", part, ann.state, notes=notes)  # nothing edited: nothing kept
    assert len(list(folder.glob("*.edited-*"))) == 1 and not notes
