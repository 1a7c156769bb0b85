"""Readers and evaluation for real OpenFly / AerialVLN annotation files (FORMATS.md)."""

from s2d_jax.data.aerialvln import AerialVLNRecord, load_aerialvln, ned_to_zup
from s2d_jax.data.evaluate import evaluate_file, format_table
from s2d_jax.data.openfly import OpenFlyRecord, load_openfly

__all__ = ["AerialVLNRecord", "OpenFlyRecord", "evaluate_file", "format_table",
           "load_aerialvln", "load_openfly", "ned_to_zup"]
