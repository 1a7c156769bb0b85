"""Shared semantic vocabulary of the simulated cities.

Categories and colours are indices into these tuples everywhere: in scenes,
detector descriptors, grounding outputs, instructions and prompts.
"""

from __future__ import annotations

import numpy as np

# Index 0 is a plain building; 1.. are landmark categories.
CATEGORIES: tuple[str, ...] = (
    "building", "fountain", "clock tower", "billboard", "stadium", "water tower",
    "bridge", "park", "statue", "radio tower", "church", "pagoda", "ferris wheel",
)
NUM_CATEGORIES = len(CATEGORIES)
BUILDING = 0

# The first NUM_LANDMARK_COLORS colours are used by landmarks, the rest by buildings.
COLORS: tuple[str, ...] = (
    "red", "green", "blue", "yellow", "white", "black", "orange", "purple",
    "grey", "beige", "brown",
)
NUM_COLORS = len(COLORS)
NUM_LANDMARK_COLORS = 8

COLOR_RGB = np.array(
    [
        [0.85, 0.15, 0.15],  # red
        [0.15, 0.70, 0.20],  # green
        [0.15, 0.30, 0.90],  # blue
        [0.95, 0.85, 0.15],  # yellow
        [0.95, 0.95, 0.95],  # white
        [0.08, 0.08, 0.08],  # black
        [0.98, 0.55, 0.10],  # orange
        [0.60, 0.20, 0.75],  # purple
        [0.50, 0.50, 0.52],  # grey
        [0.80, 0.72, 0.58],  # beige
        [0.50, 0.33, 0.20],  # brown
    ],
    dtype=np.float32,
)

# Detector descriptor: category one-hot ‖ colour one-hot.
DESC_DIM = NUM_CATEGORIES + NUM_COLORS
