"""Keypoint zips uploaded from the browser: the download's zip comes back exactly, the checks of
Import run, unsafe or oversized zips are refused with nothing written, unsaved edits are asked for."""

from __future__ import annotations

import io
import stat
import zipfile

import numpy as np
import pytest

from pvra_viz.keypoints import files, upload
from pvra_viz.keypoints.store import KeypointStore, UnsavedEditsError
from pvra_viz.keypoints.upload import UploadError, read_upload


def tree(folder) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


def make_zip(entries: dict[str, bytes], links: tuple[str, ...] = ()) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            if name in links:
                info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(info, data)
    return buf.getvalue()


def entries_of(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist()}


@pytest.fixture
def source(demo, tmp_path):
    """A store whose keypoints were edited and downloaded (the zip a user keeps on a laptop)."""
    store = KeypointStore(tmp_path / "laptop")
    ann = store.get(demo, "housing")
    store.edit(demo, "housing", lambda a: a.set_position(ann.state.keypoints[0].uid, [0.021, 0.0, 0.01]))
    return store


def test_the_downloaded_zip_comes_back_exactly_and_only_drafts_are_written(demo, source, tmp_path):
    data = source.zip_bytes(demo)
    server = tmp_path / "server" / "annotations"
    store = KeypointStore(server)
    up = read_upload("demo_keypoints.zip", data, demo, selected_part="Nema17")
    assert sorted(u.part for u in up.parts) == sorted(demo.parts) and up.notes == []
    warnings = store.import_upload(demo, up)
    assert warnings == []
    for name in demo.parts:
        mine, theirs = store.get(demo, name).state, source.get(demo, name).state
        assert np.array_equal(mine.points, theirs.points)  # exact: shortest round-trip floats
        assert [k.origin for k in mine.keypoints] == [k.origin for k in theirs.keypoints]
        assert store.get(demo, name).dirty  # loaded, not exported
    assert store.get(demo, "housing").state.keypoints[0].origin == "manual"
    # Nothing but the autosaved drafts, each inside annotations/<kit>/<part>/.
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file() and "laptop" not in p.parts)
    assert written == sorted(f"server/annotations/demo/{n}/keypoints.draft.json{lock}" for n in demo.parts
                             for lock in ("", ".lock"))  # the draft and its fcntl lock file
    # Undo gives back what the editor held before.
    before = KeypointStore(tmp_path / "fresh").get(demo, "housing").state.points
    store.undo(demo, "housing")
    assert np.array_equal(store.get(demo, "housing").state.points, before)


def test_one_part_zip_and_flat_files_and_part_folders(demo, source, tmp_path):
    one = source.zip_bytes(demo, ["housing"])
    up = read_upload("demo_housing_keypoints.zip", one, demo, selected_part="Nema17")
    assert [u.part for u in up.parts] == ["housing"]  # the part named in the zip, not the one open
    flat = {name.split("/")[-1]: d for name, d in entries_of(one).items()}
    up = read_upload("flat.zip", make_zip(flat), demo, selected_part="carrier")
    assert [u.part for u in up.parts] == ["carrier"]
    with pytest.raises(UploadError, match="choose the part"):
        read_upload("flat.zip", make_zip(flat), demo, selected_part=None)
    folders = {name.split("/", 1)[1]: d for name, d in entries_of(source.zip_bytes(demo)).items()}
    up = read_upload("parts.zip", make_zip(folders), demo, selected_part=None)
    assert sorted(u.part for u in up.parts) == sorted(demo.parts)
    # A plain PVN3D folder (farthest.txt only) and the litter of other tools are fine.
    pvn3d = {"kps/housing/farthest.txt": flat["farthest.txt"], "kps/housing/readme.md": b"x",
             "__MACOSX/kps/._farthest.txt": b"\0", "kps/housing/.DS_Store": b"\0"}
    up = read_upload("pvn3d.zip", make_zip(pvn3d), demo, selected_part=None)
    assert [u.part for u in up.parts] == ["housing"] and list(up.parts[0].files) == ["farthest.txt"]
    assert any("readme.md" in n for n in up.notes) and any("made for kit 'kps'" in n for n in up.notes)
    store = KeypointStore(tmp_path / "server")
    store.import_upload(demo, up)
    assert {k.origin for k in store.get(demo, "housing").state.keypoints} == {"imported"}


@pytest.mark.parametrize("name", ["../evil/farthest.txt", "demo/../../farthest.txt", "/etc/farthest.txt",
                                  "demo\\housing\\farthest.txt", "C:/demo/housing/farthest.txt",
                                  "demo/ho using/farthest.txt", "demo/./housing/farthest.txt"])
def test_unsafe_entry_names_are_refused_and_nothing_is_written(demo, tmp_path, name):
    before = tree(tmp_path)
    with pytest.raises(UploadError) as e:
        read_upload("evil.zip", make_zip({name: b"0 0 0\n"}), demo, selected_part="housing")
    assert "evil.zip" in str(e.value) and repr(name) in str(e.value)
    assert tree(tmp_path) == before


def test_links_bombs_and_junk_are_refused(demo, tmp_path, monkeypatch):
    with pytest.raises(UploadError, match="is a link"):
        read_upload("l.zip", make_zip({"demo/housing/farthest.txt": b"/etc/passwd"},
                                      links=("demo/housing/farthest.txt",)), demo, None)
    big = make_zip({"demo/housing/farthest.txt": b"0" * (upload.MAX_ENTRY_BYTES + 1)})
    assert len(big) < 100_000  # small on the wire, large unpacked
    with pytest.raises(UploadError, match="too large for a keypoint file"):
        read_upload("bomb.zip", big, demo, None)
    with pytest.raises(UploadError, match="too large for keypoint files"):
        read_upload("huge.zip", b"PK" + b"\0" * upload.MAX_UPLOAD_BYTES, demo, None)
    monkeypatch.setattr(upload, "MAX_TOTAL_BYTES", 1000)
    with pytest.raises(UploadError, match="uncompressed"):
        read_upload("many.zip", make_zip({f"demo/{p}/farthest.txt": b"0 0 0\n" * 60 for p in demo.parts}), demo, None)
    monkeypatch.setattr(upload, "MAX_ENTRIES", 3)
    with pytest.raises(UploadError, match="too many"):
        read_upload("many.zip", make_zip({f"demo/{p}/farthest.txt": b"0 0 0\n" for p in demo.parts}), demo, None)
    with pytest.raises(UploadError, match="not a zip file"):
        read_upload("notes.zip", b"hello", demo, None)
    with pytest.raises(UploadError, match="no keypoint files"):
        read_upload("empty.zip", make_zip({"a/readme.md": b"x"}), demo, None)
    with pytest.raises(UploadError, match="has no part"):
        read_upload("other.zip", make_zip({"nema/rotor/farthest.txt": b"0 0 0\n"}), demo, None)
    with pytest.raises(UploadError, match="all alike"):
        read_upload("mixed.zip", make_zip({"farthest.txt": b"0 0 0\n", "demo/housing/farthest.txt": b"0 0 0\n"}),
                    demo, "housing")


def test_the_checks_of_import_run_on_an_upload(demo, source, tmp_path):
    entries = entries_of(source.zip_bytes(demo, ["housing"]))
    meta = entries["demo/housing/keypoints.json"].replace(demo.parts["housing"].mesh_sha256.encode(), b"0" * 64)
    store = KeypointStore(tmp_path / "server")
    up = read_upload("old.zip", make_zip({**entries, "demo/housing/keypoints.json": meta}), demo, None)
    warnings = store.import_upload(demo, up)
    assert any("mesh of part 'housing' has changed" in w for w in warnings)
    # Millimetres instead of metres, in a plain PVN3D file: loaded, with the warning that says so.
    pts_mm = files.parse_points(entries["demo/housing/farthest.txt"], "x") * 1000
    up = read_upload("mm.zip", make_zip({"housing/farthest.txt": files.format_rows(pts_mm).encode()}), demo, None)
    warnings = KeypointStore(tmp_path / "server2").import_upload(demo, up)
    assert any("not on the surface of 'housing'" in w and "millimetres" in w for w in warnings)
    # A file that is not keypoints: refused, naming the file inside the zip.
    up = read_upload("bad.zip", make_zip({"demo/housing/farthest.txt": b"1 2\n"}), demo, None)
    with pytest.raises(files.KeypointFileError, match="bad.zip:demo/housing/farthest.txt"):
        store.import_upload(demo, up)


def test_unsaved_edits_are_never_silently_replaced(demo, source, tmp_path):
    data = source.zip_bytes(demo)
    store = KeypointStore(tmp_path / "server")
    ann = store.get(demo, "carrier")
    store.edit(demo, "carrier", lambda a: a.delete(ann.state.keypoints[-1].uid))
    edited = store.get(demo, "carrier").state
    housing_before = store.get(demo, "housing").state
    with pytest.raises(UnsavedEditsError) as e:
        store.import_upload(demo, read_upload("k.zip", data, demo, None))
    assert e.value.parts == ["carrier"]
    assert store.get(demo, "carrier").state == edited and store.get(demo, "housing").state == housing_before
    store.import_upload(demo, read_upload("k.zip", data, demo, None), replace_unsaved=True)
    assert np.array_equal(store.get(demo, "carrier").state.points, source.get(demo, "carrier").state.points)
    store.undo(demo, "carrier")
    assert store.get(demo, "carrier").state == edited
    # An upload not yet exported counts as unsaved too; exported, everything is safe on disk and
    # the next upload needs no question.
    with pytest.raises(UnsavedEditsError) as e:
        store.import_upload(demo, read_upload("k.zip", data, demo, None))
    assert "housing" in e.value.parts
    store.export_all(demo)
    store.import_upload(demo, read_upload("k.zip", data, demo, None))
