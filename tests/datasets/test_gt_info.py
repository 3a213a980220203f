"""``pvra-viz gt-info`` (issue 29.3): scene_gt_info.json and masks as bop_toolkit defines them, written
into a BOP dataset without replacing what another tool wrote.

The reference below is bop_toolkit's own code path, transcribed (``scripts/calc_gt_info.py``,
``calc_gt_masks.py``, ``bop_toolkit_lib/visibility.py`` and ``misc.py``): the object rendered on
every pixel of a canvas three times the image, the image cut out of its middle, distance images,
the bop19 visibility test, ``calc_2d_bbox``. Its renderer is a plain cast of every canvas pixel
through the model moved into the camera frame, where gt-info moves the rays into the model frame
and casts only inside the projected box: the two must agree to BOP's tolerances.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from pvra_viz import geometry
from pvra_viz.datasets.gt_info import DELTA_MM, ModelCaster, image_info
from pvra_viz.datasets.synth import SynthConfig, generate

ROOT = Path(__file__).resolve().parents[2]


# -- bop_toolkit, transcribed ------------------------------------------------------------------

def depth_im_to_dist_im_fast(depth_im, K):
    xs, ys = np.meshgrid(np.arange(depth_im.shape[1]), np.arange(depth_im.shape[0]))
    Xs = np.multiply(xs - K[0, 2], depth_im) * (1.0 / K[0, 0])
    Ys = np.multiply(ys - K[1, 2], depth_im) * (1.0 / K[1, 1])
    return np.sqrt(Xs.astype(np.float64) ** 2 + Ys.astype(np.float64) ** 2 + depth_im.astype(np.float64) ** 2)


def estimate_visib_mask_gt(d_test, d_gt, delta):
    d_diff = d_gt.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_gt > 0)


def calc_2d_bbox(xs, ys):
    return [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]


def render_large(mesh_vertices_m, faces, T_cam_obj, K, width, height):
    """Depth (mm) of the object alone on the 3x canvas, every pixel cast."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(geometry.transform_points(T_cam_obj, mesh_vertices_m).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    u, v = np.meshgrid(np.arange(3 * width), np.arange(3 * height))
    cx, cy = K[0, 2] + width, K[1, 2] + height
    d = np.stack([(u - cx) / K[0, 0], (v - cy) / K[1, 1], np.ones_like(u, float)], -1).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(d), d], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(3 * height, 3 * width)
    return np.where(np.isfinite(t), t * 1000.0, 0.0)


def bop_gt_info(depth_mm, K, mesh_vertices_m, faces, T_cam_obj, delta=DELTA_MM):
    """calc_gt_info.py's loop body and calc_gt_masks.py's masks for one pose."""
    im_height, im_width = depth_mm.shape
    depth_gt_large = render_large(mesh_vertices_m, faces, T_cam_obj, K, im_width, im_height)
    depth_gt = depth_gt_large[im_height:2 * im_height, im_width:2 * im_width]
    dist_gt = depth_im_to_dist_im_fast(depth_gt, K)
    dist_im = depth_im_to_dist_im_fast(depth_mm, K)
    visib_gt = estimate_visib_mask_gt(dist_im, dist_gt, delta)
    obj_mask_gt_large = depth_gt_large > 0
    obj_mask_gt = dist_gt > 0
    px_count_all = np.sum(obj_mask_gt_large)
    px_count_valid = np.sum(dist_im[obj_mask_gt] > 0)
    px_count_visib = visib_gt.sum()
    visib_fract = px_count_visib / float(px_count_all) if px_count_all > 0 else 0.0
    bbox = [-1, -1, -1, -1]
    if px_count_visib > 0:
        ys, xs = obj_mask_gt_large.nonzero()
        bbox = calc_2d_bbox(xs - im_width, ys - im_height)
    bbox_visib = [-1, -1, -1, -1]
    if px_count_visib > 0:
        ys, xs = visib_gt.nonzero()
        bbox_visib = calc_2d_bbox(xs, ys)
    entry = {"px_count_all": int(px_count_all), "px_count_valid": int(px_count_valid),
             "px_count_visib": int(px_count_visib), "visib_fract": float(visib_fract),
             "bbox_obj": [int(e) for e in bbox], "bbox_visib": [int(e) for e in bbox_visib]}
    return entry, obj_mask_gt, visib_gt


# -- fixtures -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def noisy_bop(tmp_path_factory, nema17_kit) -> Path:
    """Nema17 in the BOP layout with sensor noise (missing depth at edges, holes): the
    visibility test's missing-depth rule matters there."""
    out = tmp_path_factory.mktemp("gtinfo") / "noisy_bop"
    generate(nema17_kit, out, SynthConfig(width=160, height=120, views_per_step=2, seed=11, format="bop", noise=True,
                                          distractors=2), progress=False)
    return out


def _images(root: Path):
    """(scene folder, image id, K, depth mm, [(obj_id, T_cam_obj)]) of every image."""
    for scene in sorted((root / "train").iterdir()):
        gt = json.loads((scene / "scene_gt.json").read_text())
        cam = json.loads((scene / "scene_camera.json").read_text())
        for im, poses in gt.items():
            K = np.asarray(cam[im]["cam_K"], float).reshape(3, 3)
            raw = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            depth_mm = raw.astype(np.float64) * cam[im]["depth_scale"]
            yield scene, im, K, depth_mm, [(p["obj_id"], geometry.T_from_bop(p["cam_R_m2c"], p["cam_t_m2c"])) for p in poses]


def _run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "pvra_viz.cli", "gt-info", *map(str, args), "--quiet"], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _strip_to_a_capture(src: Path, dst: Path) -> Path:
    """What a recording gives before annotation: images, scene_gt.json, scene_camera.json, models;
    no scene_gt_info.json, no masks, no manifest of the generator."""
    shutil.copytree(src, dst)
    (dst / ".pvra-viz-synth.json").unlink(missing_ok=True)
    for scene in (dst / "train").iterdir():
        (scene / "scene_gt_info.json").unlink(missing_ok=True)
        shutil.rmtree(scene / "mask", ignore_errors=True)
        shutil.rmtree(scene / "mask_visib", ignore_errors=True)
    return dst


# -- the definitions --------------------------------------------------------------------------------

@pytest.mark.parametrize("dataset", ["nema17_bop", "noisy_bop"])
def test_gt_info_agrees_with_bop_toolkits_definitions(dataset, request, nema17_kit):
    root = request.getfixturevalue(dataset)
    order = {i + 1: name for i, name in enumerate(nema17_kit.order)}
    casters = {oid: ModelCaster.of_mesh(nema17_kit.parts[name].mesh) for oid, name in order.items()}
    n_poses = n_cut = n_occluded = 0
    for scene, im, K, depth_mm, poses in _images(root):
        ours = image_info([casters[o] for o, _ in poses], [T for _, T in poses], K, depth_mm / 1000.0)
        for (oid, T), info in zip(poses, ours):
            mesh = nema17_kit.parts[order[oid]].mesh
            ref, mask, visib = bop_gt_info(depth_mm, K, np.asarray(mesh.vertices), np.asarray(mesh.faces), T)
            where = f"{scene.name}/{im} obj {oid}"
            assert abs(info.entry["visib_fract"] - ref["visib_fract"]) <= 0.01, (where, info.entry, ref)
            for key in ("bbox_obj", "bbox_visib"):
                assert np.abs(np.subtract(info.entry[key], ref[key])).max() <= 1, (where, key, info.entry, ref)
            for key in ("px_count_all", "px_count_valid", "px_count_visib"):
                assert abs(info.entry[key] - ref[key]) <= max(2, 0.01 * ref[key]), (where, key, info.entry, ref)
            for a, b in ((info.mask, mask), (info.mask_visib, visib)):
                assert (a ^ b).sum() <= max(2, 0.01 * b.sum()), where
            n_poses += 1
            n_cut += ref["px_count_all"] > mask.sum()  # partly outside the image: the large canvas counts it
            n_occluded += 0 < ref["visib_fract"] < 0.95
    assert n_poses >= 15 and n_occluded >= 3, (n_poses, n_occluded)


def test_a_pose_cut_by_the_image_border_counts_its_pixels_outside():
    """px_count_all and bbox_obj cover the whole silhouette (BOP renders 3x the image): a cube
    half outside the left border has bbox_obj starting below 0 and visib_fract about 1/2."""
    import trimesh

    cube = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    T = geometry.make_T(np.eye(3), np.array([-0.4 * 80 / 200, 0.0, 0.4]))  # centred on the left edge (u = 0)
    depth = np.zeros((120, 160))
    caster = ModelCaster.of_mesh(cube)
    u, v, d = caster.render_depth(K, 160, 120, T)
    inside = u >= 0
    depth[v[inside], u[inside]] = d[inside]
    info = image_info([caster], [T], K, depth)[0]
    ref = bop_gt_info(depth * 1000.0, K, np.asarray(cube.vertices), np.asarray(cube.faces), T)[0]
    assert info.entry["bbox_obj"][0] < -10 and info.entry["bbox_obj"] == ref["bbox_obj"]
    assert 0.4 < info.entry["visib_fract"] < 0.6 and info.entry["px_count_all"] == ref["px_count_all"]
    assert info.entry["bbox_visib"][0] == 0


def test_the_images_render_is_the_canvas_render_cut_to_the_image_at_every_stride():
    """render_depth on the image (Snap's, from rays made once per camera) gives the very pixels
    and depths of the canvas render (rays made per pose) that lie in the image, on the stride's
    grid; the cached rays are the image's and change with K."""
    import trimesh
    from scipy.spatial.transform import Rotation

    from pvra_viz.datasets.gt_info import image_rays

    cube = trimesh.creation.box(extents=(0.05, 0.04, 0.03))
    K = np.array([[200.0, 0, 80.5], [0, 210.0, 59.5], [0, 0, 1]])
    caster = ModelCaster.of_mesh(cube)
    for T in (geometry.make_T(np.eye(3), np.array([-0.16, 0.0, 0.4])),  # across the left border
              geometry.make_T(Rotation.from_rotvec([0.5, 0.5, 0.0]).as_matrix(), np.array([0.01, 0.02, 0.3]))):
        U, V, D = caster.render_depth(K, 160, 120, T)  # the canvas: 3 x the image
        for stride in (1, 2, 3):
            u, v, d = caster.render_depth(K, 160, 120, T, pad=False, stride=stride)
            keep = (U >= 0) & (U < 160) & (V >= 0) & (V < 120) & (U % stride == 0) & (V % stride == 0)
            assert len(u) > 30
            np.testing.assert_array_equal(u, U[keep])
            np.testing.assert_array_equal(v, V[keep])
            np.testing.assert_array_equal(d, D[keep])
    rays = image_rays(K, 160, 120)
    np.testing.assert_allclose(rays.directions[59, 120], [(120 - 80.5) / 200.0, (59 - 59.5) / 210.0, 1.0])
    np.testing.assert_allclose(rays.norms, np.linalg.norm(rays.directions, axis=-1))
    assert image_rays(K * [[1.1], [1], [1]], 160, 120).directions[59, 120, 0] != rays.directions[59, 120, 0]


# -- the command ------------------------------------------------------------------------------------

def test_gt_info_writes_what_the_dataset_view_reads_and_never_replaces_foreign_files(nema17_bop, tmp_path):
    from pvra_viz.datasets import open_dataset

    # A generator's (or bop_toolkit's) files are not replaced without --overwrite; nothing changes.
    copy = tmp_path / "synth_copy"
    shutil.copytree(nema17_bop, copy)
    before = _hashes(copy)
    r = _run(copy)
    assert r.returncode == 2
    assert "scene_gt_info.json" in r.stderr and "--overwrite" in r.stderr and "Nothing was changed" in r.stderr
    assert _hashes(copy) == before

    # A capture with poses but no info or masks: gt-info writes them, and the BOP reader's labels follow.
    capture = _strip_to_a_capture(nema17_bop, tmp_path / "capture")
    r = _run(capture)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["failed"] == 0 and summary["images"] == 12 and summary["poses"] > 12
    scene = capture / "train" / "000003"
    info = json.loads((scene / "scene_gt_info.json").read_text())
    gt = json.loads((scene / "scene_gt.json").read_text())
    assert set(info) == set(gt) and all(len(info[k]) == len(gt[k]) for k in gt)
    assert (scene / ".pvra-viz-gt-info.json").is_file()
    ours = open_dataset(capture)
    theirs = open_dataset(nema17_bop)
    for index in range(ours.count(3)):
        a, b = ours.sample(3, index), theirs.sample(3, index)
        target = a.kit.order.index(a.target) + 1
        seen_a, seen_b = a.labels == target, b.labels == target
        # the generator labels by the first surface hit, gt-info by the depth test: the same pixels
        # up to the 15 mm tolerance where parts touch
        assert (seen_a & seen_b).sum() >= 0.9 * max(seen_b.sum(), 1), index

    # Its own files it replaces; a mask the user edited it does not.
    assert _run(capture).returncode == 0
    edited = scene / "mask_visib" / "000000_000000.png"
    cv2.imwrite(str(edited), np.zeros((120, 160), np.uint8))
    r = _run(capture)
    assert r.returncode == 2 and "000000_000000.png" in r.stderr
    assert not cv2.imread(str(edited), cv2.IMREAD_UNCHANGED).any()
    assert _run(capture, "--overwrite").returncode == 0
    assert cv2.imread(str(edited), cv2.IMREAD_UNCHANGED).any()


def test_one_unreadable_depth_image_is_that_images_error(nema17_bop, tmp_path):
    capture = _strip_to_a_capture(nema17_bop, tmp_path / "capture")
    broken = capture / "train" / "000002" / "depth" / "000001.png"
    broken.write_bytes(b"not a png")
    r = _run(capture)
    assert r.returncode == 1
    assert "FAIL" in r.stderr and str(broken) in r.stderr
    info = json.loads((capture / "train" / "000002" / "scene_gt_info.json").read_text())
    assert "1" not in info and {"0", "2"} <= set(info)
    assert json.loads(r.stdout.strip().splitlines()[-1])["failed"] == 1


def test_an_image_key_that_is_no_id_is_that_keys_error_and_a_split_without_poses_is_named(nema17_bop, tmp_path):
    capture = _strip_to_a_capture(nema17_bop, tmp_path / "capture")
    gt_path = capture / "train" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["first"] = gt["0"]
    gt_path.write_text(json.dumps(gt))
    r = _run(capture)
    assert r.returncode == 1 and "key 'first': expected an image id" in r.stderr, r.stderr
    info = json.loads((capture / "train" / "000002" / "scene_gt_info.json").read_text())
    assert "first" not in info and "0" in info
    for scene in (capture / "train").iterdir():
        (scene / "scene_gt.json").unlink()
    r = _run(capture, "--overwrite")
    assert r.returncode == 2 and "no scene has a scene_gt.json" in r.stderr, r.stderr


def test_bad_input_is_one_line(tmp_path, nema17_bop):
    assert "no such folder" in _run(tmp_path / "missing").stderr
    r = _run(nema17_bop, "--split", "test")
    assert r.returncode == 2 and "splits found: train" in r.stderr
    r = _run(nema17_bop, "--delta-mm", "-3")
    assert r.returncode == 2 and "--delta-mm" in r.stderr and len(r.stderr.strip().splitlines()) == 1
