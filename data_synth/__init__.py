"""Synthetic data: procedural meshes, random scenes from an explicit seed, dataset writing."""

from .dataset import DEFAULT_FREE, INDEX_FORMAT, scene_seed, write_dataset, write_scene
from .meshes import blob, cube, icosphere, plane, torus, uv_sphere
from .sampler import (MESH_KINDS, SampledScene, SceneRanges, mesh_for, parameter_values,
                      perturb_scene, rng_from_seed, sample_scene)

__all__ = [
    "DEFAULT_FREE", "INDEX_FORMAT", "MESH_KINDS", "SampledScene", "SceneRanges", "blob", "cube",
    "icosphere", "mesh_for", "parameter_values", "perturb_scene", "plane", "rng_from_seed",
    "sample_scene", "scene_seed", "torus", "uv_sphere", "write_dataset", "write_scene",
]
