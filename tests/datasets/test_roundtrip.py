"""Generate on the real Nema17 meshes in each layout, read back through the readers, check the frames."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from pvra_viz import geometry
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.check import check_dataset, reprojection_errors_m
from pvra_viz.datasets.synth import T_BODY_OPTICAL, SynthConfig, generate
from pvra_viz.kits.demo import demo_kit
from pvra_viz.roles import ROLE_BASE, ROLE_TARGET

from .conftest import NEMA17_BASE, NEMA17_ORDER


def _summary(result: dict) -> dict:
    return {k: result[k] for k in ("samples", "failed", "empty_target", "reproj_mean_mm", "reproj_p95_mm")}


def test_6dapose_round_trip_lines_up(nema17_6dapose):
    ds = open_dataset(nema17_6dapose)
    assert ds.layout == "6dapose" and ds.steps == [1, 2, 3, 4] and len(ds) == 12
    assert ds.kit.order == NEMA17_ORDER and ds.kit.base == NEMA17_BASE  # from the dataset's kit.json
    result = check_dataset(ds, progress=False)
    assert result["failed"] == 0 and result["samples"] == 12, result["errors"]
    assert result["reproj_mean_mm"] < 1.0 and result["ok"], _summary(result)
    assert result["reproj_mean_mm"] < 0.5  # noise-free: only the 1 mm depth quantisation is left


def test_bop_round_trip_lines_up(nema17_bop, nema17_spec_path):
    for kit in (None, nema17_spec_path):  # its own kit.json, or the user's spec (parts matched by obj_id)
        ds = open_dataset(nema17_bop, kit=kit)
        assert ds.layout == "bop" and ds.split == "train" and ds.steps == [1, 2, 3, 4] and len(ds) == 12
        result = check_dataset(ds, progress=False)
        assert result["failed"] == 0 and result["ok"], _summary(result)
        assert result["reproj_mean_mm"] < 0.2  # depth_scale 0.1: 0.1 mm quantisation


def test_both_layouts_hold_the_same_scenes(nema17_6dapose, nema17_bop):
    a, b = open_dataset(nema17_6dapose), open_dataset(nema17_bop)
    for step, index in a.keys():
        sa, sb = a.sample(step, index), b.sample(step, index)
        assert sa.id == f"stage_{step}/{index}" and sb.id == f"{step:06d}/{index:06d}"
        assert set(sa.T_cam_part) == set(sb.T_cam_part) == set(NEMA17_ORDER)
        for part in NEMA17_ORDER:
            np.testing.assert_allclose(sa.T_cam_part[part], sb.T_cam_part[part], atol=1e-9)
        np.testing.assert_allclose(sa.K, sb.K)
        np.testing.assert_array_equal(sa.rgb, sb.rgb)
        np.testing.assert_array_equal(sa.labels, sb.labels)
        valid = sa.depth_m > 0
        np.testing.assert_array_equal(valid, sb.depth_m > 0)
        assert np.abs(sa.depth_m - sb.depth_m)[valid].max() <= 0.00051  # 1 mm vs 0.1 mm units
        np.testing.assert_allclose(sa.T_world_cam, sb.T_world_cam, atol=1e-9)
        # The 6DAPose camera body is the optical frame moved by the mount, ROS-rotated.
        np.testing.assert_allclose(geometry.invert_T(sa.extras["T_world_body"]) @ sa.T_world_cam, T_BODY_OPTICAL, atol=1e-9)


def test_6dapose_reads_real_layout_without_kit_json(nema17_6dapose, tmp_path, copy_of):
    root = copy_of(nema17_6dapose, tmp_path)
    (root / "kit.json").unlink()  # a real 6DAPose dataset: the kit comes from model_meshes/ + gt_assembly_poses.json
    ds = open_dataset(root)
    assert ds.kit.order == NEMA17_ORDER
    result = check_dataset(ds, progress=False)
    assert result["failed"] == 0 and result["ok"] and result["reproj_mean_mm"] < 0.5, _summary(result)


def test_6dapose_files_are_written_as_the_original(nema17_6dapose):
    root = nema17_6dapose
    for name in NEMA17_ORDER:
        assert (root / "model_meshes" / f"{name}.ply").is_file()
        assert (root / "model_pointcloud" / f"{name}.ply").is_file()
    assert (root / "model_meshes" / "stage_4.ply").is_file()
    poses = json.loads((root / "gt_assembly_poses.json").read_text())
    assert poses["2"]["obj_name"] == "housing.ply" and poses["2"]["t_wrt_bottom_casing"] == pytest.approx([0, 0, 50.5])
    info = json.loads((root / "models_info.json").read_text())
    assert info["0"]["diameter"] == pytest.approx(0.07678, abs=2e-4)  # metres in 6DAPose
    stage = root / "stage_3"
    for n in range(3):
        for rel in (f"rgb/{n}.png", f"depth/{n}.png", f"seg_maps/{n}_seg_map.npy", f"masks/{n}.png"):
            assert (stage / rel).is_file(), rel
    lines = (stage / "scene_camera.json").read_text().splitlines()
    assert len(lines) == 3
    for n, line in enumerate(lines):
        obj = json.loads(line)
        assert list(obj) == [str(n)]
        cam = obj[str(n)]
        assert set(cam) == {"dpt_cam_K", "cam_K", "depth_scale", "dptopt_cam_R_w2c", "dptopt_cam_t_w2c", "cam_R_w2c", "cam_t_w2c"}
        assert cam["depth_scale"] == 1.0 and len(cam["dpt_cam_K"]) == 9
    gt = json.loads((stage / "scene_gt.json").read_text().splitlines()[0])["0"]
    assert [g["obj_id"] for g in gt] == ["0", "1", "2", "3", "4"]  # strings, indexing the order
    seg = np.load(stage / "seg_maps" / "0_seg_map.npy")
    assert seg.dtype == np.uint8 and seg.shape == (120, 160)


def test_bop_files_are_written_as_bop(nema17_bop):
    root = nema17_bop
    assert sorted(p.name for p in (root / "models").glob("obj_*.ply")) == [f"obj_{i:06d}.ply" for i in range(1, 6)]
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert info["1"]["diameter"] == pytest.approx(76.78, abs=0.2)  # mm in BOP
    scene = root / "train" / "000002"
    gt = json.loads((scene / "scene_gt.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    gt_info = json.loads((scene / "scene_gt_info.json").read_text())
    assert sorted(gt, key=int) == ["0", "1", "2"] == sorted(cam, key=int) == sorted(gt_info, key=int)
    assert [g["obj_id"] for g in gt["0"]] == [1, 2, 3, 4, 5]
    assert cam["0"]["depth_scale"] == 0.1
    for j in range(5):
        for d in ("mask", "mask_visib"):
            assert (scene / d / f"000000_{j:06d}.png").is_file()
        g = gt_info["0"][j]
        assert g["px_count_visib"] <= g["px_count_all"] and 0 <= g["visib_fract"] <= 1
    camera = json.loads((root / "camera.json").read_text())
    assert (camera["width"], camera["height"]) == (160, 120)


def test_noisy_demo_dataset_lines_up(demo_noisy_6dapose):
    ds = open_dataset(demo_noisy_6dapose)
    result = check_dataset(ds, progress=False)
    assert result["failed"] == 0, result["errors"]
    # Depth noise ~ z^2 (1 mm at 0.4 m) and dropped edge pixels: still well under 1 mm on average.
    assert 0.15 < result["reproj_mean_mm"] < 1.0, _summary(result)


def test_role_labels_follow_the_kit_at_every_step(nema17_6dapose, nema17_bop, nema17_kit):
    for root in (nema17_6dapose, nema17_bop):
        ds = open_dataset(root)
        for step in ds.steps:
            st = nema17_kit.step(step)
            assert st.target == NEMA17_ORDER[step] and st.base == NEMA17_BASE[st.target]
            for index in range(ds.count(step)):
                s = ds.sample(step, index)
                assert (s.step, s.target, s.base) == (step, st.target, st.base)
                roles = s.roles()
                np.testing.assert_array_equal(roles == ROLE_TARGET, s.labels == NEMA17_ORDER.index(st.target) + 1)
                np.testing.assert_array_equal(roles == ROLE_BASE, s.labels == NEMA17_ORDER.index(st.base) + 1)
                pc = s.point_cloud(2000, seed=index)
                assert np.all((pc.role == ROLE_TARGET) == (pc.part == NEMA17_ORDER.index(st.target)))
                assert np.all((pc.role == ROLE_BASE) == (pc.part == NEMA17_ORDER.index(st.base)))


def test_assembled_parts_stand_assembled_and_loose_parts_lie_on_the_table(nema17_6dapose, nema17_kit):
    ds = open_dataset(nema17_6dapose)
    for step in ds.steps:
        s = ds.sample(step, 0)
        T_world = {p: s.T_world_cam @ T for p, T in s.T_cam_part.items()}
        root = T_world[NEMA17_ORDER[0]]
        for part in NEMA17_ORDER[1:step]:  # assembled before this step: at their assembled pose on the root
            np.testing.assert_allclose(geometry.invert_T(root) @ T_world[part], nema17_kit.parts[part].T_root_part, atol=1e-9)
        for part in NEMA17_ORDER[step:]:  # the target and the parts to come: upright, resting on the table top
            T = T_world[part]
            np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-9)
            zmin = geometry.transform_points(T, nema17_kit.parts[part].mesh.vertices)[:, 2].min()
            assert zmin == pytest.approx(0.838, abs=1e-6)
            assert np.linalg.norm(T[:2, 3] - root[:2, 3]) > 0.01


def test_camera_distribution_is_the_original_generators(nema17_6dapose):
    ds = open_dataset(nema17_6dapose)
    for step, index in ds.keys():
        s = ds.sample(step, index)
        body = s.extras["T_world_body"]
        x_axis = body[:3, 0]
        elevation = np.degrees(np.arcsin(-x_axis[2]))  # the body's x axis looks down at the scene
        assert 35 - 1e-6 <= elevation <= 65 + 1e-6
        look = s.T_world_cam[:3, 3]
        assert look[2] > 0.838 + 0.25 * np.sin(np.radians(35)) - 0.05


def test_same_seed_same_bytes_and_another_seed_differs(tmp_path):
    kit = demo_kit()
    cfg = SynthConfig(width=96, height=72, views_per_step=1, noise=True, distractors=2, format="bop")

    def digest(root: Path) -> dict[str, str]:
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    generate(kit, tmp_path / "a", cfg, progress=False)
    generate(kit, tmp_path / "b", cfg, progress=False)
    generate(kit, tmp_path / "c", SynthConfig(**{**cfg.__dict__, "seed": 1}), progress=False)
    a, b, c = digest(tmp_path / "a"), digest(tmp_path / "b"), digest(tmp_path / "c")
    assert a == b
    assert a["train/000001/rgb/000000.png"] != c["train/000001/rgb/000000.png"]


def test_reprojection_errors_of_one_part(nema17_6dapose):
    ds = open_dataset(nema17_6dapose)
    s = ds.sample(3, 1)
    err = reprojection_errors_m(s, "housing")
    assert err.ndim == 1 and err.size > 20 and err.max() < 0.003
    assert reprojection_errors_m(s, "no_such_part").size == 0


@pytest.mark.parametrize("n_points", [None, 700])
def test_sample_with_cloud_is_sample_then_point_cloud(nema17_6dapose, nema17_bop, n_points):
    for root in (nema17_6dapose, nema17_bop):
        ds = open_dataset(root)
        s, pc = ds.sample_with_cloud(2, 1, n_points, seed=5)
        ref = ds.sample(2, 1).point_cloud(n_points, seed=5)
        for field in ("xyz", "rgb", "normals", "role", "part", "pixel"):
            np.testing.assert_array_equal(getattr(pc, field), getattr(ref, field))
        assert s.id == ds.global_id(2, 1)
