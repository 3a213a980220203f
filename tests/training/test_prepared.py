"""Issue 30: the prepared-view cache on disk (pvra-viz prepare; train reads it memory-mapped),
loader workers that give the same weights as the training thread, bf16 autocast on CPU."""

from __future__ import annotations

import os
import shutil
import threading

import numpy as np
import pytest
import torch

from tests.datasets.conftest import nema17_bop, nema17_kit, nema17_spec_path  # noqa: F401  (fixtures)
from tests.models.conftest import ANNOTATIONS, TINY, tiny_config, tiny_set_args


def _views_equal(a, b) -> None:
    for name in ("pixel", "xyz", "normals", "rgb", "image"):
        x, y = getattr(a.cands, name), getattr(b.cands, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert (a.cands.n_off, a.cands.width, a.cands.height) == (b.cands.n_off, b.cands.width, b.cands.height)
    assert (a.cands.plane is None) == (b.cands.plane is None)
    if a.cands.plane is not None:
        assert np.array_equal(a.cands.plane, b.cands.plane)
    for name in ("role", "kp_target", "kp_assembled", "twist"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.diameter_m, a.step, a.sample_id, a.twist_weight) == (b.diameter_m, b.step, b.sample_id, b.twist_weight)


def test_prepare_writes_every_view_as_training_would_make_it(demo_small, demo_small_dataset, demo_keypoints,
                                                            tmp_path, capsys):
    """`pvra-viz prepare` on 2 processes: one file per view, each read back (memory-mapped) equal
    bit for bit to the view made in memory, its arrays backed by the file, not by the process."""
    from pvra_viz.cli import main
    from pvra_viz.models.data import make_view
    from pvra_viz.models.prepared import open_prepared

    cache = tmp_path / "cache"
    rc = main(["prepare", str(demo_small), "--annotations", str(ANNOTATIONS), "--jobs", "2", "--cache", str(cache),
               "--quiet", *tiny_set_args()])
    out = capsys.readouterr().out
    assert rc == 0 and "8 of 8 views prepared" in out
    prepared = open_prepared(demo_small_dataset, tiny_config(), demo_keypoints, cache)
    assert str(prepared.folder) in out
    assert sorted(p.name for p in prepared.views_dir.iterdir()) == [f"{s}_{i:06d}.view" for s in (1, 2, 3, 4)
                                                                    for i in (0, 1)]
    assert prepared.missing() == []
    for i, (step, index) in enumerate(demo_small_dataset.keys()):
        got = prepared.view(i)
        assert _backed_by_memmap(got.cands.xyz) and _backed_by_memmap(got.cands.image)  # the file's pages
        _views_equal(got, make_view(demo_small_dataset.sample(step, index), tiny_config(), demo_keypoints, seed=i))


def _backed_by_memmap(a: np.ndarray) -> bool:
    while a is not None:
        if isinstance(a, np.memmap):
            return True
        a = a.base if isinstance(a.base, np.ndarray) else None
    return False


def test_a_changed_setting_or_file_makes_a_new_cache_never_a_stale_read(demo_small, tmp_path):
    from pvra_viz.datasets import open_dataset
    from pvra_viz.models.prepared import open_prepared
    from pvra_viz.models.targets import load_kit_keypoints

    data = tmp_path / "data"
    shutil.copytree(demo_small, data)
    ds = open_dataset(data)
    kp = load_kit_keypoints(ds.kit, ANNOTATIONS, 8)
    cache = tmp_path / "cache"
    first = open_prepared(ds, tiny_config(), kp, cache).folder
    assert open_prepared(ds, tiny_config(), kp, cache).folder == first  # the same inputs: the same folder
    assert open_prepared(ds, tiny_config(max_candidates=1024), kp, cache).folder != first
    assert open_prepared(ds, tiny_config(n_points=128), kp, cache).folder != first  # the table padding's count
    assert open_prepared(ds, tiny_config(fusion_width=48), kp, cache).folder == first  # the network's size: no matter
    image = next(p for p in sorted(data.rglob("*.png")))
    st = image.stat()
    os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # the image rewritten
    assert open_prepared(ds, tiny_config(), kp, cache).folder != first


def test_a_kit_edited_outside_the_dataset_a_linked_folder_and_the_split_make_new_caches(demo_small, tmp_path):
    """What the files' fingerprint alone missed: a kit spec kept outside the dataset (its assembled
    poses shape the keypoint targets), a folder linked into the dataset, and a BOP dataset's split."""
    import json

    from pvra_viz.datasets import open_dataset
    from pvra_viz.kits.spec import write_kit
    from pvra_viz.models.prepared import open_prepared
    from pvra_viz.models.targets import load_kit_keypoints

    data = tmp_path / "data"
    shutil.copytree(demo_small, data)
    spec = write_kit(open_dataset(data).kit, tmp_path / "kit")
    ds = open_dataset(data, kit=str(spec))
    kp = load_kit_keypoints(ds.kit, ANNOTATIONS, 8)
    cache = tmp_path / "cache"
    first = open_prepared(ds, tiny_config(), kp, cache).folder
    doc = json.loads(spec.read_text())
    part = next(iter(doc["assembled"]))
    doc["assembled"][part]["t"] = [x + 1.0 for x in doc["assembled"][part]["t"]]  # 1 mm along each axis
    spec.write_text(json.dumps(doc))
    edited = open_dataset(data, kit=str(spec))
    assert open_prepared(edited, tiny_config(), kp, cache).folder != first

    # A stage's depth folder linked in from elsewhere, rewritten there.
    depth = data / "stage_1" / "depth"
    shutil.move(depth, tmp_path / "depth_elsewhere")
    depth.symlink_to(tmp_path / "depth_elsewhere", target_is_directory=True)
    linked = open_prepared(open_dataset(data), tiny_config(), kp, cache).folder
    image = next(iter(sorted((tmp_path / "depth_elsewhere").iterdir())))
    st = image.stat()
    os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert open_prepared(open_dataset(data), tiny_config(), kp, cache).folder != linked


def test_the_split_of_a_bop_dataset_is_in_the_cache_key(nema17_bop, tmp_path):  # noqa: F811
    from pvra_viz.datasets import open_dataset
    from pvra_viz.models.prepared import open_prepared
    from pvra_viz.models.targets import KitKeypoints

    data = tmp_path / "bop"
    shutil.copytree(nema17_bop, data)
    shutil.copytree(data / "train", data / "test")  # the same files under another split's name
    train, test = open_dataset(data, split="train"), open_dataset(data, split="test")
    kp = KitKeypoints(8, {p: np.zeros((8, 3)) for p in train.kit.parts}, {}, {}, [])
    cache = tmp_path / "cache"
    assert open_prepared(train, tiny_config(), kp, cache).folder != open_prepared(test, tiny_config(), kp, cache).folder


def test_a_frame_without_any_depth_is_listed_and_skipped(demo_small, tmp_path, capsys):
    import cv2

    from pvra_viz.cli import main

    data = tmp_path / "data"
    shutil.copytree(demo_small, data)
    dead = sorted((data / "stage_3" / "depth").glob("*.png"))[0]
    shape = cv2.imread(str(dead), cv2.IMREAD_UNCHANGED).shape
    cv2.imwrite(str(dead), np.zeros(shape, np.uint16))  # a sensor that gave nothing
    rc = main(["prepare", str(data), "--annotations", str(ANNOTATIONS), "--jobs", "1", "--cache",
               str(tmp_path / "cache"), "--quiet", *tiny_set_args()])
    captured = capsys.readouterr()
    assert rc == 1 and "7 of 8 views prepared" in captured.out
    assert "no pixel of its depth image has a depth" in captured.err


def test_two_processes_claiming_one_new_cache_root_both_succeed(tmp_path):
    """The first one's marker, half written (its temporary file), is not someone else's file."""
    from pvra_viz.models.prepared import ROOT_MARKER, _claim_root

    root = tmp_path / "cache"
    root.mkdir()
    (root / f".{ROOT_MARKER}.x1y2z3.pvra-tmp").write_text("")
    _claim_root(root)
    assert (root / ROOT_MARKER).is_file()


def test_a_stopped_preparation_resumes_with_only_what_is_missing(demo_small_dataset, demo_keypoints, tmp_path):
    from pvra_viz.models.prepared import prepare

    cache = tmp_path / "cache"
    prepared = prepare(demo_small_dataset, tiny_config(), demo_keypoints, cache, indices=[0, 1, 2], progress=False)
    assert prepared.missing() == [3, 4, 5, 6, 7]
    kept = {p.name: p.stat().st_mtime_ns for p in prepared.views_dir.iterdir()}
    # What a write cut off mid-file leaves: a temporary, never a view; it is cleared and redone.
    (prepared.views_dir / ".3_000001.view.abc123.pvra-tmp").write_bytes(b"PVRAVIEW\x00")
    prepare(demo_small_dataset, tiny_config(), demo_keypoints, cache, progress=False)
    names = sorted(p.name for p in prepared.views_dir.iterdir())
    assert len(names) == 8 and not any(n.startswith(".") for n in names)
    assert all(prepared.views_dir.joinpath(n).stat().st_mtime_ns == t for n, t in kept.items())  # not rewritten


def test_an_unreadable_sample_is_listed_and_skipped_by_prepare_and_train(demo_small, tmp_path, capsys):
    from pvra_viz.cli import main

    data = tmp_path / "data"
    shutil.copytree(demo_small, data)
    bad = sorted((data / "stage_2").rglob("*.png"))[0]
    bad.write_bytes(b"not a png")
    cache = tmp_path / "cache"
    rc = main(["prepare", str(data), "--annotations", str(ANNOTATIONS), "--jobs", "1", "--cache", str(cache), "--quiet",
               *tiny_set_args()])
    captured = capsys.readouterr()
    assert rc == 1 and "7 of 8 views prepared" in captured.out
    assert "skipped:" in captured.err and bad.name in captured.err
    rc = main(["train", "--data", str(data), "--annotations", str(ANNOTATIONS), "--epochs", "1", "--batch", "4",
               "--cache", str(cache), "--out", str(tmp_path / "run"), "--quiet", *tiny_set_args()])
    captured = capsys.readouterr()
    assert rc == 0 and "skipping 1 sample(s)" in captured.err and bad.name in captured.err
    assert (tmp_path / "run" / "last.pth.tar").is_file()


def test_a_folder_that_is_not_a_cache_is_refused_untouched(demo_small, tmp_path, capsys):
    from pvra_viz.cli import main

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    rc = main(["prepare", str(demo_small), "--annotations", str(ANNOTATIONS), "--cache", str(mine), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and str(mine) in err and "not a pvra-viz cache" in err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    rc = main(["prepare", str(demo_small), "--annotations", str(ANNOTATIONS), "--jobs", "0"])
    assert rc == 2 and "--jobs 0" in capsys.readouterr().err


def test_a_second_process_waits_for_the_first_and_then_finds_the_views_prepared(demo_small_dataset, demo_keypoints,
                                                                               tmp_path):
    """The lock: while one process holds the cache's lock, another asking for it waits; when the
    lock is released it prepares only what is still missing (here, everything: the first wrote nothing)."""
    from pvra_viz.io import file_lock
    from pvra_viz.models.prepared import open_prepared, prepare

    cache = tmp_path / "cache"
    prepared = open_prepared(demo_small_dataset, tiny_config(), demo_keypoints, cache)
    done = threading.Event()

    def second():
        prepare(demo_small_dataset, tiny_config(), demo_keypoints, cache, indices=[0], progress=False)
        done.set()

    with file_lock(prepared.folder / "prepare"):
        t = threading.Thread(target=second, daemon=True)
        t.start()
        assert not done.wait(1.0)  # held: it waits
        assert prepared.missing([0]) == [0]
    assert done.wait(120)
    assert prepared.missing([0]) == []


def _train(demo_small, out, *extra):
    from pvra_viz.cli import main
    from pvra_viz.models.checkpoint import load_checkpoint

    assert main(["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "2", "--batch", "2",
                 "--seed", "5", "--out", str(out), "--quiet", "--corruption-rate", "0.3", "--corruptions",
                 "depth_noise", *tiny_set_args(), *extra]) == 0
    return load_checkpoint(out / "last.pth.tar").model_state


def test_the_same_weights_from_the_cache_from_memory_and_with_two_loader_workers(demo_small, tmp_path, monkeypatch):
    """A seed gives the same weights whether the views come from the disk cache or from memory,
    and with the points and augmentation drawn on the training thread or on 2 persistent worker
    processes over 2 epochs (the epoch travels with each index)."""
    import pvra_viz.models.data as data

    memory = _train(demo_small, tmp_path / "memory", "--cache", "none")
    cached = _train(demo_small, tmp_path / "cached", "--cache", str(tmp_path / "cache"))
    drawn_by = tmp_path / "drawn_by.txt"
    real_example = data.example

    def example(*args, **kwargs):  # the workers are forked: they call this too, and say who they are
        with open(drawn_by, "a") as f:
            f.write(f"{os.getpid()}\n")
        return real_example(*args, **kwargs)

    monkeypatch.setattr(data, "example", example)
    workers = _train(demo_small, tmp_path / "workers", "--cache", str(tmp_path / "cache"), "--workers", "2")
    pids = drawn_by.read_text().split()
    assert len(pids) == 16 and len(set(pids)) == 2 and str(os.getpid()) not in pids  # 8 views x 2 epochs, 2 workers
    for k in memory:
        assert torch.equal(memory[k], cached[k]), k
        assert torch.equal(memory[k], workers[k]), k


def test_bf16_autocast_trains_on_cpu_and_its_float32_checkpoint_predicts(demo_small, demo_small_dataset, tmp_path):
    from pvra_viz.models.checkpoint import load_checkpoint
    from pvra_viz.predictors.pvra import PvraPredictor

    fp32 = _train(demo_small, tmp_path / "fp32")
    bf16 = _train(demo_small, tmp_path / "bf16", "--precision", "bf16")
    weights = [k for k, v in bf16.items() if v.is_floating_point()]
    assert weights and all(bf16[k].dtype == torch.float32 for k in weights)
    assert any(not torch.equal(bf16[k], fp32[k]) for k in weights)  # it did run another arithmetic
    ck = load_checkpoint(tmp_path / "bf16" / "last.pth.tar")
    assert ck.config["training"]["precision"] == "bf16" and ck.config["model"]["n_points"] == TINY["n_points"]
    pred = PvraPredictor(tmp_path / "bf16" / "last.pth.tar").predict(demo_small_dataset.sample(2, 0))
    assert pred is not None


@pytest.mark.parametrize("value", ["fp16"])
def test_an_unknown_precision_is_one_line(demo_small, tmp_path, value, capsys):
    from pvra_viz.cli import main

    with pytest.raises(SystemExit):
        main(["train", "--data", str(demo_small), "--precision", value, "--out", str(tmp_path / "r")])
    assert "--precision" in capsys.readouterr().err


def test_prepare_never_imports_torch(demo_small, tmp_path):
    """Making views needs no torch (models/views.py): a prepare in a fresh interpreter fills the
    cache without importing it (1.3 s of a prepare's fixed 3.7 s, measured)."""
    import subprocess
    import sys

    code = ("import sys\nfrom pvra_viz.cli import main\n"
            f"rc = main(['prepare', {str(demo_small)!r}, '--annotations', {str(ANNOTATIONS)!r}, '--jobs', '1', "
            f"'--limit', '4', '--cache', {str(tmp_path / 'cache')!r}, '--quiet'])\n"
            "print(rc, 'torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["0", "False"], out.stdout + out.stderr
    assert len(list((tmp_path / "cache").rglob("*.view"))) == 4


def test_a_damaged_view_file_is_named_with_what_to_do(tmp_path):
    import json
    import struct

    from pvra_viz.models.prepared import _MAGIC, PreparedError, read_view

    header = json.dumps({"arrays": {}, "n_off": 0}).encode()  # a header that lacks the arrays
    path = tmp_path / "1_000000.view"
    path.write_bytes(_MAGIC + struct.pack("<I", len(header)) + header + bytes(64))
    with pytest.raises(PreparedError, match=r"1_000000.view: unreadable prepared view \(KeyError: 'pixel'\); delete it"):
        read_view(path)
    path.write_bytes(b"garbage")
    with pytest.raises(PreparedError, match="not a prepared view"):
        read_view(path)
