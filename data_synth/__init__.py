"""Synthetic data: procedural meshes (and, later, scenes) for tests and examples."""

from .meshes import blob, cube, icosphere, plane, torus, uv_sphere

__all__ = ["blob", "cube", "icosphere", "plane", "torus", "uv_sphere"]
