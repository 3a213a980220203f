"""Kits by name or path: the one place that knows the built-in kit's name.

``spec.py`` reads kits from disk and ``demo.py`` builds the procedural kit from spec's types; this
module sits above both, so the flow is one way (spec <- demo <- catalog) and neither of the two
needs the other's name.
"""

from __future__ import annotations

from pathlib import Path

from pvra_viz.kits.demo import demo_kit
from pvra_viz.kits.spec import Kit, load_kit_path

DEMO = "demo"  # the name that selects the built-in kit (also what no --kit means)


def load_kit(name_or_path: str | Path | None) -> Kit:
    """Load a kit: ``None`` or ``"demo"`` (built in), a spec JSON file, or a 6DAPose folder.
    Raises :class:`~pvra_viz.kits.spec.KitError` saying what was expected."""
    if name_or_path is None or str(name_or_path) == DEMO:
        return demo_kit()
    return load_kit_path(name_or_path)
