"""The simulator's side of the semantic vocabulary (``s2d_jax.interface`` holds the names).

Which colours landmarks take and the RGB the renderer paints for every colour id of
``interface.COLORS``.
"""

from __future__ import annotations

import numpy as np

# The first NUM_LANDMARK_COLORS colours are used by landmarks, the rest by buildings.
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
