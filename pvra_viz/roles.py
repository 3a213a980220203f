"""The three classes PVRA segments, and the colours every view uses for them."""

from __future__ import annotations

import numpy as np

ROLE_BACKGROUND = 0
ROLE_TARGET = 1
ROLE_BASE = 2
ROLE_NAMES = {ROLE_BACKGROUND: "background", ROLE_TARGET: "target", ROLE_BASE: "base"}


def hex_to_rgb(hex_colour: str) -> tuple[int, int, int]:
    h = hex_colour.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


# Role colours (points and meshes).
TARGET_HEX = "#E6550D"
BASE_HEX = "#3182BD"
OTHER_HEX = "#9E9E9E"
# Box colours (the paper's): the target's current pose and its assembled pose.
TARGET_BOX_HEX = "#31A354"
ASSEMBLY_BOX_HEX = "#DE2D26"

TARGET_RGB = hex_to_rgb(TARGET_HEX)
BASE_RGB = hex_to_rgb(BASE_HEX)
OTHER_RGB = hex_to_rgb(OTHER_HEX)
TARGET_BOX_RGB = hex_to_rgb(TARGET_BOX_HEX)
ASSEMBLY_BOX_RGB = hex_to_rgb(ASSEMBLY_BOX_HEX)

ROLE_RGB = np.array([OTHER_RGB, TARGET_RGB, BASE_RGB], dtype=np.uint8)  # indexed by role
