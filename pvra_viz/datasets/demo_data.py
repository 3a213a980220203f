"""The embedded demo dataset: generated from the demo kit on first use and cached.

Cache folder: ``$PVRA_VIZ_CACHE`` if set, else ``$XDG_CACHE_HOME/pvra-viz`` or ``~/.cache/pvra-viz``.
The dataset lives in a sub-folder named after the generator version, the demo kit version and a
hash of the configuration, so a change of any regenerates it. It is generated into a temporary
folder and renamed into place: a process that finds the folder finds it complete, and two
processes generating at once both end up with the same valid dataset (the second rename loses
and its copy is dropped).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from pvra_viz.datasets.synth import GENERATOR_VERSION, SynthConfig, generate_into
from pvra_viz.kits.demo import DEMO_KIT_VERSION

# 640x480, 6 views per step, 6DAPose layout, with every randomisation on: ~24 frames, a few seconds.
DEMO_CONFIG = SynthConfig(views_per_step=6, seed=0, width=640, height=480, format="6dapose", noise=True,
                          colours="metal", lighting="random", layout="view", distractors=2)
COMPLETE_FILE = ".complete"


def cache_root() -> Path:
    from pvra_viz.io import user_cache_dir

    return user_cache_dir()


def demo_key(config: SynthConfig = DEMO_CONFIG) -> str:
    digest = hashlib.sha256(json.dumps(config.to_json(), sort_keys=True).encode()).hexdigest()[:10]
    return f"demo-dataset-g{GENERATOR_VERSION}-k{DEMO_KIT_VERSION}-{digest}"


def demo_dataset_path(progress: bool = True, config: SynthConfig = DEMO_CONFIG, root: Path | None = None) -> Path:
    """The demo dataset's folder (6DAPose layout), generating it first if the cache lacks it."""
    from pvra_viz.kits.demo import demo_kit

    root = cache_root() if root is None else Path(root)
    final = root / demo_key(config)
    if (final / COMPLETE_FILE).is_file():
        return final
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=root))
    try:
        generate_into(demo_kit(), tmp, config, progress=progress, desc="demo dataset", staged=True)
        (tmp / COMPLETE_FILE).write_text(json.dumps({"generator_version": GENERATOR_VERSION,
                                                     "demo_kit_version": DEMO_KIT_VERSION}))
        for attempt in range(3):
            try:
                os.rename(tmp, final)
                break
            except OSError:
                if (final / COMPLETE_FILE).is_file():
                    return final  # another process finished first; ours is dropped below
                if attempt == 2:
                    raise
                # A stale, incomplete folder (not made by this rename): move it aside, then retry.
                stale = Path(tempfile.mkdtemp(prefix=f".{final.name}.stale-", dir=root))
                try:
                    os.rename(final, stale / "old")
                except OSError:
                    pass
                shutil.rmtree(stale, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final
