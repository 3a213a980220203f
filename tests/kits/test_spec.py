"""Loading kits: the real Nema17 reducer through a spec and a 6DAPose folder, and every bad kit."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from pvra_viz.kits.catalog import load_kit
from pvra_viz.kits.spec import KitError, write_kit
from tests.conftest import NEMA17_DIAMETER_MM, NEMA17_DIR, NEMA17_ORDER, NEMA17_T_MM, nema17_spec_dict, require_nema17


@pytest.fixture(autouse=True)
def _real_meshes():
    """Every test here reads the real Nema17 meshes (or makes bad copies of them)."""
    require_nema17()


def test_real_nema17_kit_from_spec(nema17_spec):
    kit = load_kit(nema17_spec)
    assert kit.name == "nema17_reducer"
    assert kit.order == NEMA17_ORDER
    for name, d in NEMA17_DIAMETER_MM.items():
        assert abs(kit.parts[name].diameter_mm - d) < 0.1, (name, kit.parts[name].diameter_mm)
    for name, t in NEMA17_T_MM.items():
        np.testing.assert_allclose(kit.parts[name].T_root_part[:3, 3], np.array(t) / 1000)
        np.testing.assert_allclose(kit.parts[name].T_root_part[:3, :3], np.eye(3))
    assert [(s.index, s.target, s.base) for s in kit.steps] == [
        (1, "sun_gear", "Nema17"), (2, "housing", "Nema17"), (3, "carrier", "housing"), (4, "cover", "housing")]
    assert kit.step(3).assembled == ("Nema17", "sun_gear", "housing")
    # The cover's assembled pose in its base's (the housing's) frame: 84.5 - 50.5 mm up.
    np.testing.assert_allclose(kit.T_base_target("cover")[:3, 3], [0, 0, 0.034])
    # Housing extents 42 x 42 x 31 mm (the real mesh), in metres inside.
    np.testing.assert_allclose(kit.parts["housing"].bbox_max - kit.parts["housing"].bbox_min, [0.042, 0.042, 0.031], atol=2e-4)
    assert kit.parts["cover"].symmetry_transforms().shape == (315, 4, 4)


def test_base_defaults_to_the_previous_part(tmp_path):
    spec = nema17_spec_dict(base={})
    path = tmp_path / "k.json"
    path.write_text(json.dumps(spec))
    kit = load_kit(path)
    assert [s.base for s in kit.steps] == ["Nema17", "sun_gear", "housing", "carrier"]


def test_mm_units_and_relative_paths(tmp_path):
    import trimesh

    src = trimesh.load(NEMA17_DIR / "cover.ply", force="mesh")
    src.apply_scale(1000.0)
    (tmp_path / "meshes").mkdir()
    src.export(tmp_path / "meshes" / "cover_mm.ply")
    shutil.copy(NEMA17_DIR / "housing.ply", tmp_path / "meshes" / "housing_m.ply")
    spec = {"name": "mm_kit", "units": "mm",
            "parts": [{"name": "housing", "mesh": "meshes/housing_m.ply"}, {"name": "cover", "mesh": "meshes/cover_mm.ply"}],
            "order": ["housing", "cover"], "assembled": {"cover": {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 34]}}}
    (tmp_path / "kit.json").write_text(json.dumps(spec))
    kit = load_kit(tmp_path)  # a folder holding kit.json
    assert abs(kit.parts["cover"].diameter_mm - 53.85) < 0.1
    assert kit.parts["housing"].diameter_mm < 0.1  # metre mesh read as mm: 1000x too small, as declared


def _6dapose_kit_folder(folder) -> dict:
    """model_meshes/ with the Nema17 parts and their gt_assembly_poses.json; returns the poses."""
    (folder / "model_meshes").mkdir()
    poses = {}
    for i, name in enumerate(NEMA17_ORDER):
        shutil.copy(NEMA17_DIR / f"{name}.ply", folder / "model_meshes" / f"{name}.ply")
        poses[str(i)] = {"obj_id": str(i), "obj_name": f"{name}.ply", "R_wrt_bottom_casing": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                         "t_wrt_bottom_casing": list(NEMA17_T_MM.get(name, (0, 0, 0)))}
    (folder / "gt_assembly_poses.json").write_text(json.dumps(poses))
    return poses


def test_6dapose_folder_is_a_kit(tmp_path):
    _6dapose_kit_folder(tmp_path)
    kit = load_kit(tmp_path)
    assert kit.order == NEMA17_ORDER
    np.testing.assert_allclose(kit.parts["carrier"].T_root_part[:3, 3], [0, 0, 0.0775])
    assert kit.parts["sun_gear"].obj_id == 1


def test_a_malformed_6dapose_kit_is_a_kit_error_naming_the_file_and_field(tmp_path):
    from pvra_viz.kits.spec import KitError

    poses = _6dapose_kit_folder(tmp_path)
    poses_path, info_path = tmp_path / "gt_assembly_poses.json", tmp_path / "models_info.json"
    for bad_poses, bad_info, expected in (
            ([1, 2], None, "gt_assembly_poses.json: expected an object keyed by part, got list"),
            ({**poses, "9": "housing.ply"}, None, "entry '9': expected an object"),
            (poses, {"1": {"symmetries_continuous": [{"offset": [0, 0, 0]}]}},
             "entry '1' field 'symmetries_continuous[0]'.axis: expected 3 finite numbers"),
            (poses, {"1": {"symmetries_discrete": [[1, 2, 3]]}}, "field 'symmetries_discrete[0]': expected 16 finite"),
            (poses, {"1": {"symmetries_discrete": [[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}},
             "not a rotation matrix"),
            (poses, [1], "models_info.json: expected an object keyed by obj id")):
        poses_path.write_text(json.dumps(bad_poses))
        if bad_info is None:
            info_path.unlink(missing_ok=True)
        else:
            info_path.write_text(json.dumps(bad_info))
        with pytest.raises(KitError, match=re.escape(expected)):
            load_kit(tmp_path)


def test_kit_round_trips_through_write_kit(tmp_path):
    kit = load_kit("demo")
    spec_path = write_kit(kit, tmp_path / "demo_copy")
    again = load_kit(spec_path)
    assert again.order == kit.order and again.base == kit.base
    for name in kit.order:
        np.testing.assert_allclose(again.parts[name].T_root_part, kit.parts[name].T_root_part, atol=1e-12)
        np.testing.assert_allclose(again.parts[name].mesh.vertices, kit.parts[name].mesh.vertices, atol=1e-7)
        assert len(again.parts[name].symmetries_discrete) == len(kit.parts[name].symmetries_discrete)


def _write(tmp_path, spec) -> str:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(spec) if not isinstance(spec, str) else spec)
    return str(path)


def assert_bad_kit(tmp_path, mutate, match):
    spec = nema17_spec_dict()
    mutate(spec)
    path = _write(tmp_path, spec)
    with pytest.raises(KitError, match=match) as info:
        load_kit(path)
    assert path in str(info.value), "the error must name the spec file"
    return str(info.value)


def test_missing_mesh(tmp_path):
    msg = assert_bad_kit(tmp_path, lambda s: s["parts"][1].update(mesh="/nonexistent/sun.ply"), r"mesh file not found")
    assert "parts[1] ('sun_gear')" in msg and "/nonexistent/sun.ply" in msg


def test_unreadable_mesh(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    assert_bad_kit(tmp_path, lambda s: s["parts"][0].update(mesh=str(tmp_path / "junk.ply")), r"parts\[0\].*(cannot read mesh|is empty)")


def test_empty_mesh(tmp_path):
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                                        "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    assert_bad_kit(tmp_path, lambda s: s["parts"][2].update(mesh=str(tmp_path / "empty.ply")), r"parts\[2\].*(empty|cannot read)")


def test_nan_vertices(tmp_path):
    (tmp_path / "nan.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                      "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                                      "0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n")
    assert_bad_kit(tmp_path, lambda s: s["parts"][3].update(mesh=str(tmp_path / "nan.ply")), r"parts\[3\].*NaN")


def test_part_in_order_not_in_parts(tmp_path):
    assert_bad_kit(tmp_path, lambda s: s["order"].append("planet"), r"order\[5\].*'planet' is not in 'parts'")


def test_rotation_not_orthonormal(tmp_path):
    assert_bad_kit(tmp_path, lambda s: s["assembled"]["housing"].update(R=[1, 0, 0, 0, 2, 0, 0, 0, 1]),
         r"assembled\.housing'\.R.*not a rotation")


def test_reflection_is_not_a_rotation(tmp_path):
    assert_bad_kit(tmp_path, lambda s: s["assembled"]["cover"].update(R=[1, 0, 0, 0, 1, 0, 0, 0, -1]), r"determinant")


def test_unknown_unit(tmp_path):
    assert_bad_kit(tmp_path, lambda s: s.update(units="cm"), r"field 'units': expected 'm' or 'mm', got 'cm'")


def test_base_assembled_after_its_target(tmp_path):
    msg = assert_bad_kit(tmp_path, lambda s: s["base"].update(housing="cover", cover="Nema17"),
               r"base\.housing'.*'cover' must be assembled before its target 'housing'")
    assert "step 4" in msg


def test_base_cycle(tmp_path):
    assert_bad_kit(tmp_path, lambda s: s["base"].update(housing="carrier", carrier="housing"), r"cycle (housing|carrier) -> ")


def test_not_json(tmp_path):
    path = _write(tmp_path, "{not json")
    with pytest.raises(KitError, match="not valid JSON"):
        load_kit(path)


def test_wrong_kit_path_says_what_it_expected(tmp_path):
    with pytest.raises(KitError, match="6DAPose"):
        load_kit(tmp_path)
    with pytest.raises(KitError, match="no such file"):
        load_kit(tmp_path / "nope.json")


# ---------------------------------------------------------------------------------------------
# insertion_axis (issue 17): optional per part, part frame, defaults to the symmetry axis, else z


def test_insertion_axis_declared_defaults_and_round_trip(tmp_path):
    import math

    from pvra_viz.kits.spec import Part

    spec = nema17_spec_dict()
    spec["parts"][4]["insertion_axis"] = [0, 0, -2]  # the cover goes on from above: normalised, sign kept
    spec["parts"][2]["symmetries_continuous"] = []  # the housing: no symmetry at all -> z
    spec["parts"][3]["symmetries_continuous"] = [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]  # carrier: its axis
    kit = load_kit(_write(tmp_path, spec))
    np.testing.assert_allclose(kit.parts["cover"].insertion_axis, [0, 0, -1])
    np.testing.assert_allclose(kit.parts["housing"].insertion_axis, [0, 0, 1])
    np.testing.assert_allclose(kit.parts["carrier"].insertion_axis, [0, 1, 0])
    np.testing.assert_allclose(kit.parts["sun_gear"].insertion_axis, [0, 0, 1])  # its continuous Z symmetry
    # A part with only a discrete rotation symmetry: the rotation's axis (a 3-fold about x here).
    c, s = math.cos(2 * math.pi / 3), math.sin(2 * math.pi / 3)
    S = np.eye(4)
    S[1:3, 1:3] = [[c, -s], [s, c]]
    part = Part("p", kit.parts["carrier"].mesh, symmetries_discrete=[S])
    np.testing.assert_allclose(part.insertion_axis, [1, 0, 0], atol=1e-12)
    # Written back by write_kit and read again: the declared axis survives, the defaults stay defaults.
    again = load_kit(write_kit(kit, tmp_path / "written"))
    np.testing.assert_allclose(again.parts["cover"].insertion_axis, [0, 0, -1])
    assert again.parts["housing"].insertion_axis_declared is None


def test_insertion_axis_is_the_axis_refinement_and_the_twist_code_use(tmp_path):
    """Errors are split along the axis that refine-X searches about: the smallest declared
    rotation's (a 4-fold about z here), not the first one listed (a flip about x), sign positive."""
    import math

    from pvra_viz.kits.spec import Part
    from pvra_viz.kits.symmetry import symmetry_axis

    mesh = load_kit(_write(tmp_path, nema17_spec_dict())).parts["carrier"].mesh
    flip_x = np.diag([1.0, -1.0, -1.0, 1.0])
    quarter_about_minus_z = np.eye(4)
    c, s = math.cos(math.pi / 2), math.sin(-math.pi / 2)  # 90 degrees about -z
    quarter_about_minus_z[:2, :2] = [[c, -s], [s, c]]
    part = Part("p", mesh, symmetries_discrete=[flip_x, quarter_about_minus_z])
    np.testing.assert_allclose(part.insertion_axis, [0, 0, 1], atol=1e-12)
    axis, _, order = symmetry_axis(part)
    assert order == 4
    np.testing.assert_allclose(abs(float(np.dot(axis, part.insertion_axis))), 1.0, atol=1e-12)


@pytest.mark.parametrize("value, expected", [
    ([0, 0], "expected 3 finite numbers"),
    ([0, "up", 1], "expected 3 finite numbers"),
    ([0, float("nan"), 1], "expected 3 finite numbers"),
    ([0, 0, 0], "must not be zero"),
])
def test_bad_insertion_axis_names_file_part_and_field(tmp_path, value, expected):
    msg = assert_bad_kit(tmp_path, lambda s: s["parts"][3].update(insertion_axis=value), expected)
    assert "parts[3] ('carrier')" in msg and "field 'insertion_axis'" in msg
