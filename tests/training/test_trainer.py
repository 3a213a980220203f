"""The trainer on tiny data: the command writes its log and checkpoints, a seed makes it
deterministic on CPU, missing keypoints say how to make them, and torchrun with gloo runs it on 2
processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from tests.models.conftest import ANNOTATIONS, tiny_set_args


def test_train_command_writes_log_and_checkpoints_that_load(demo_small, tmp_path):
    from pvra_viz.cli import main
    from pvra_viz.models.checkpoint import load_checkpoint

    out = tmp_path / "run"
    rc = main(["train", "--data", str(demo_small), "--val", str(demo_small), "--annotations", str(ANNOTATIONS),
               "--epochs", "2", "--batch", "4", "--out", str(out), "--val-limit", "2", "--quiet",
               "--corruption-rate", "0.5", "--corruptions", "occlusion,depth_noise", *tiny_set_args()])
    assert rc == 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2]
    assert {"train_loss", "val_ssa", "val_acc_0.15", "val_sla_auc"} <= set(log[0])
    ck = load_checkpoint(out / "last.pth.tar")
    assert ck.epoch == 1 and ck.config["model"]["n_points"] == 256
    assert ck.config["kit"]["order"] == ["Nema17", "sun_gear", "housing", "carrier", "cover"]
    assert set(ck.config["keypoints"]["points"]) == set(ck.config["kit"]["order"])
    assert ck.config["training"]["data_summary"]["samples"] == {"1": 2, "2": 2, "3": 2, "4": 2}
    # The corruptions it trained against, recorded with the run (issue 28.4).
    assert ck.config["training"]["corruption_rate"] == 0.5
    assert list(ck.config["training"]["corruptions"]) == ["occlusion", "depth_noise"]
    assert (out / "best.pth.tar").is_file()


def test_train_is_deterministic_on_cpu_with_a_seed(demo_small, tmp_path):
    from pvra_viz.cli import main
    from pvra_viz.models.checkpoint import load_checkpoint

    states = []
    for name in ("a", "b"):
        assert main(["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1",
                     "--batch", "4", "--limit", "4", "--seed", "3", "--out", str(tmp_path / name), "--quiet",
                     *tiny_set_args()]) == 0
        states.append(load_checkpoint(tmp_path / name / "last.pth.tar").model_state)
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_missing_keypoints_say_how_to_make_them(demo_small, tmp_path, capsys):
    from pvra_viz.cli import main

    rc = main(["train", "--data", str(demo_small), "--annotations", str(tmp_path / "none"), "--epochs", "1",
               "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "no 8 keypoints for part 'Nema17'" in err and "pvra-viz keypoints" in err


def test_init_starts_from_a_checkpoint_and_adds_the_twist_head_fresh(demo_small, tmp_path, capsys):
    """Fine-tuning: --init loads a checkpoint from before the twist head into a network with it;
    the loaded tensors start where the file left them, the twist head starts fresh; a checkpoint
    of another network is refused with the file named."""
    from pvra_viz.cli import main
    from pvra_viz.models.checkpoint import load_checkpoint

    common = ["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1", "--batch", "4",
              "--limit", "4", "--quiet", *tiny_set_args()]
    assert main([*common, "--out", str(tmp_path / "old")]) == 0
    old = load_checkpoint(tmp_path / "old" / "last.pth.tar")
    assert not any(k.startswith("twist.") for k in old.model_state)
    capsys.readouterr()
    assert main([*common, "--out", str(tmp_path / "new"), "--init", str(tmp_path / "old" / "last.pth.tar"),
                 "--lr", "0", "--set", "twist_code=true"]) == 0
    assert "fresh: twist" in capsys.readouterr().out
    new = load_checkpoint(tmp_path / "new" / "last.pth.tar")
    assert any(k.startswith("twist.") for k in new.model_state)
    # With a zero learning rate the loaded weights are unchanged (batch-norm statistics aside).
    conv = [k for k in old.model_state if k.endswith("conv1.weight")]
    assert conv and all(torch.equal(old.model_state[k], new.model_state[k]) for k in conv)
    rc = main([*common, "--out", str(tmp_path / "bad"), "--init", str(tmp_path / "old" / "last.pth.tar"),
               "--set", "fusion_width=48"])
    err = capsys.readouterr().err
    assert rc == 2 and "--init" in err and "last.pth.tar" in err and "other shapes" in err


def test_init_folds_a_resized_image_stem_into_a_space_to_depth_network(demo_small, tmp_path, capsys):
    """--init from a checkpoint trained on the half-size image into a network with the
    space-to-depth stem at full resolution: conv1 starts folded (the same features), every other
    tensor as the file has it."""
    from pvra_viz.cli import main
    from pvra_viz.models.checkpoint import load_checkpoint
    from pvra_viz.models.network import fold_stem_weights

    common = ["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1", "--batch", "4",
              "--limit", "4", "--quiet", *tiny_set_args()]
    assert main([*common, "--out", str(tmp_path / "half")]) == 0
    old = load_checkpoint(tmp_path / "half" / "last.pth.tar")
    assert main([*common, "--out", str(tmp_path / "s2d"), "--init", str(tmp_path / "half" / "last.pth.tar"),
                 "--lr", "0", "--set", "image_scale=1.0", "--set", "cnn_stem_input=space_to_depth"]) == 0
    new = load_checkpoint(tmp_path / "s2d" / "last.pth.tar")
    assert new.config["model"]["cnn_stem_input"] == "space_to_depth"
    assert torch.equal(new.model_state["rgb.conv1.weight"], fold_stem_weights(old.model_state["rgb.conv1.weight"]))
    assert torch.equal(new.model_state["rgb.layer1.0.conv1.weight"], old.model_state["rgb.layer1.0.conv1.weight"])


def test_torchrun_with_gloo_on_two_cpu_processes_writes_one_checkpoint_that_loads(demo_small, tmp_path):
    from pvra_viz.models.checkpoint import load_checkpoint
    from pvra_viz.predictors.pvra import PvraPredictor

    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "pvra_viz.cli", "train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS),
           "--epochs", "1", "--batch", "2", "--limit", "8", "--out", str(out), "--quiet", *tiny_set_args()]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == ["best.pth.tar", "last.pth.tar", "log.jsonl"]
    assert len((out / "log.jsonl").read_text().splitlines()) == 1  # rank 0 alone logs
    ck = load_checkpoint(out / "last.pth.tar")
    assert ck.config["training"]["world_size"] == 2
    PvraPredictor(ck)  # the DDP-trained weights load into a plain network


def test_torchrun_with_a_skipped_sample_and_max_minutes_ends_on_every_process(demo_small, tmp_path):
    """Two things that desynchronised the processes: a batch whose one view could not be read
    (that process skipped its step while the other waited in the gradient all-reduce), and
    --max-minutes, which rank 0 alone re-planned (the others went on into another epoch)."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(demo_small, data)
    sorted((data / "stage_2").rglob("*.png"))[0].write_bytes(b"not a png")
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "pvra_viz.cli", "train", "--data", str(data), "--annotations", str(ANNOTATIONS),
           "--epochs", "3", "--batch", "1", "--max-minutes", "0.001", "--cache", str(tmp_path / "cache"),
           "--out", str(out), "--quiet", *tiny_set_args()]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "stopping after epoch 1" in proc.stdout
    assert len((out / "log.jsonl").read_text().splitlines()) == 1


def test_a_resumed_run_without_validation_makes_its_last_checkpoint_the_best(demo_small, tmp_path):
    from pvra_viz.cli import main

    out = tmp_path / "run"
    common = ["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--batch", "4", "--limit", "4",
              "--out", str(out), "--quiet", *tiny_set_args()]
    assert main([*common, "--epochs", "1"]) == 0
    assert main([*common, "--epochs", "2", "--resume"]) == 0
    assert (out / "best.pth.tar").read_bytes() == (out / "last.pth.tar").read_bytes()


def test_a_run_stopped_after_an_epoch_and_resumed_ends_with_the_weights_of_one_that_was_not(demo_small, tmp_path,
                                                                                             monkeypatch):
    """--resume continues where the run stopped: the same epochs' orders (before, a resumed run
    drew the first epoch's order again), the same learning rates, so the same weights to the bit."""
    import pvra_viz.models.checkpoint as checkpoint
    from pvra_viz.cli import main
    from pvra_viz.models.checkpoint import load_checkpoint

    common = ["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--batch", "2", "--limit", "8",
              "--epochs", "3", "--cache", str(tmp_path / "cache"), "--quiet", *tiny_set_args()]
    assert main([*common, "--out", str(tmp_path / "whole")]) == 0
    save = checkpoint.save_checkpoint

    def stop_after_the_first_epoch(path, **fields):
        save(path, **fields)
        if path.name == "last.pth.tar":
            raise KeyboardInterrupt  # what a user's Ctrl-C after epoch 1 leaves

    monkeypatch.setattr(checkpoint, "save_checkpoint", stop_after_the_first_epoch)
    with pytest.raises(KeyboardInterrupt):
        main([*common, "--out", str(tmp_path / "stopped")])
    monkeypatch.setattr(checkpoint, "save_checkpoint", save)
    assert main([*common, "--out", str(tmp_path / "stopped"), "--resume"]) == 0
    whole = load_checkpoint(tmp_path / "whole" / "last.pth.tar").model_state
    resumed = load_checkpoint(tmp_path / "stopped" / "last.pth.tar").model_state
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)


def test_max_minutes_shortens_the_plan_and_never_lengthens_it_again():
    """The run of BENCHMARKS.md's sixth session: a first epoch of 1026 s (the cache filled too) in a
    50-minute budget plans 2 epochs; a faster second one (884 s) must not plan a third from the
    learning rate's floor."""
    from pvra_viz.training.trainer import plan_epochs

    planned = plan_epochs(1, 3, 3000 - 1041, 1041)
    assert planned == 2
    assert plan_epochs(2, planned, 3000 - 1937, 896) == 2
    assert plan_epochs(1, 3, 3000 - 600, 600) == 3  # time for all: the plan stands
    assert plan_epochs(1, 3, 10, 600) == 1  # no time for another
