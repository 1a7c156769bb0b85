"""Entry points: the main job and the benchmark."""
