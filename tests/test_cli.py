"""The command line as a user types it: python app.py, pvra-viz."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, timeout=60):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_busy_port_is_refused_plainly():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        result = _run("app.py", "--port", str(port))
    assert result.returncode == 2
    assert f"port {port} on 127.0.0.1 is busy" in result.stderr
    assert "--port" in result.stderr


def test_bad_kit_is_reported_in_the_terminal(tmp_path):
    bad = tmp_path / "k.json"
    bad.write_text('{"name": "k", "parts": [], "order": ["a", "b"]}')
    result = _run("app.py", "--kit", str(bad), "--port", "0")
    assert result.returncode == 2
    assert "cannot load kit" in result.stderr and str(bad) in result.stderr and "order[0]" in result.stderr


def test_app_starts_prints_url_and_warns_for_network_host():
    proc = subprocess.Popen([sys.executable, "app.py", "--host", "0.0.0.0", "--port", "0"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "open http://" in line:
                break
        assert any("open http://localhost:" in l for l in lines), lines
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert "WARNING: listening on 0.0.0.0" in err


def test_pvra_viz_help_lists_the_commands():
    result = _run("-m", "pvra_viz.cli", "--help")
    assert result.returncode == 0
    for name in ("app", "synth", "check-data", "keypoints"):
        assert name in result.stdout
    result = _run("-m", "pvra_viz.cli", "nonsense")
    assert result.returncode == 2 and "unknown command 'nonsense'" in result.stderr


def test_malformed_inputs_of_train_and_predict_are_one_line_naming_the_option(tmp_path, capsys):
    """Found trying each command with malformed input: each was a traceback before."""
    from pvra_viz.cli import main

    (tmp_path / "weights.pt").write_text("not a torch file")
    import torch

    torch.save([torch.zeros(2)], tmp_path / "list.pt")
    data = str(tmp_path / "no_data")  # never opened: each input is checked first
    for argv, message in (
            (["train", "--data", data, "--set", "n_points=abc"], "--set 'n_points=abc': field 'n_points' must be like 2048 (int), got 'abc'"),
            (["train", "--data", data, "--set", "sa_mlps=5"], "--set 'sa_mlps=5': field 'sa_mlps' must be like"),
            (["train", "--data", data, "--cnn-weights", str(tmp_path / "weights.pt")],
             f"--cnn-weights {tmp_path / 'weights.pt'}: not a torch file of plain tensors"),
            (["train", "--data", data, "--cnn-weights", str(tmp_path / "list.pt")],
             f"--cnn-weights {tmp_path / 'list.pt'}: expected a state dict (names -> tensors), got list")):
        assert main([*argv, "--out", str(tmp_path / "run"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit) as e:  # argparse: usage and one error line, exit 2
        main(["predict", "--pred", "gt", "--data", data, "--steps", "a,b", "--out", str(tmp_path / "p.jsonl")])
    assert e.value.code == 2
    assert "argument --steps: expected step numbers separated by commas" in capsys.readouterr().err

