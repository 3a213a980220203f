"""Shared fixtures: the real Nema17 meshes (read from ../shared, never copied into the project)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

def _find_nema17() -> Path:
    """$PVRA_NEMA17_DIR, else ../shared/cad/nema17 beside the checkout (where CI and sessions have it)."""
    if os.environ.get("PVRA_NEMA17_DIR"):
        return Path(os.environ["PVRA_NEMA17_DIR"])
    candidates = [Path(__file__).resolve().parents[2] / "shared" / "cad" / "nema17", Path("/work/shared/cad/nema17")]
    return next((c for c in candidates if (c / "Nema17.ply").is_file()), candidates[0])


NEMA17_DIR = _find_nema17()


def require_nema17() -> Path:
    """The real meshes, or a skip (a failure in CI: the tests on real data must run there)."""
    if not (NEMA17_DIR / "Nema17.ply").is_file():
        reason = f"real Nema17 meshes not found at {NEMA17_DIR} (set PVRA_NEMA17_DIR)"
        if os.environ.get("CI"):
            pytest.fail(f"tests on the real Nema17 meshes must run in CI: {reason}")
        pytest.skip(reason)
    return NEMA17_DIR
NEMA17_ORDER = ["Nema17", "sun_gear", "housing", "carrier", "cover"]
NEMA17_T_MM = {"sun_gear": (0, 0, 58.5), "housing": (0, 0, 50.5), "carrier": (0, 0, 77.5), "cover": (0, 0, 84.5)}
NEMA17_DIAMETER_MM = {"Nema17": 76.78, "sun_gear": 27.07, "housing": 61.74, "carrier": 35.63, "cover": 53.85}


def nema17_spec_dict(mesh_dir: Path = NEMA17_DIR, base: dict | None = None) -> dict:
    """The paper's Nema17 kit as a spec (continuous Z symmetry for every part, as the paper)."""
    return {
        "name": "nema17_reducer",
        "units": "m",
        "parts": [{"name": n, "mesh": str(mesh_dir / f"{n}.ply"), "obj_id": i + 1,
                   "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}], "symmetries_discrete": []}
                  for i, n in enumerate(NEMA17_ORDER)],
        "order": list(NEMA17_ORDER),
        "assembled": {n: {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": list(t)} for n, t in NEMA17_T_MM.items()},
        "base": base if base is not None else {"sun_gear": "Nema17", "housing": "Nema17", "carrier": "housing", "cover": "housing"},
    }


@pytest.fixture
def nema17_spec(tmp_path) -> Path:
    require_nema17()
    path = tmp_path / "nema17_kit.json"
    path.write_text(json.dumps(nema17_spec_dict()))
    return path


# No test hangs silently: pyproject.toml sets pytest-timeout's limit (every thread's stack, then
# the run ends). Without the plugin (a bare pytest), faulthandler does the same job.
try:
    import pytest_timeout  # noqa: F401
except ImportError:
    import faulthandler

    FALLBACK_TIMEOUT_S = 900

    @pytest.fixture(autouse=True)
    def _stacks_if_stuck():
        faulthandler.dump_traceback_later(FALLBACK_TIMEOUT_S, exit=True)
        yield
        faulthandler.cancel_dump_traceback_later()


# Generated data (the demo dataset) goes to a throw-away cache, never the user's.
import tempfile as _tempfile

os.environ.setdefault("PVRA_VIZ_CACHE", _tempfile.mkdtemp(prefix="pvra-viz-test-cache-"))
