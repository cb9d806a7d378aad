"""The layers go one way: diffphong (the renderer) <- fitting and data_synth <- diffphong_apps
(command line, demo, bench). Checked in fresh processes (what an import loads and changes)
and on the source (what each package imports from the others)."""

from __future__ import annotations

import ast
import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("diffphong", "fitting", "data_synth", "diffphong_apps")
#: what each package may import of the others (the layers)
ALLOWED = {"diffphong": set(), "fitting": {"diffphong"}, "data_synth": {"diffphong"},
           "diffphong_apps": {"diffphong", "fitting", "data_synth"}}


def _fresh(code: str, **env) -> dict:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, cwd=ROOT, env=dict(os.environ, **env), check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_import_diffphong_loads_only_the_renderer_and_changes_nothing():
    out = _fresh("""
import json, sys, threading
before = {t.name for t in threading.enumerate()}
import diffphong, diffphong.memory
after = {t.name for t in threading.enumerate()}
print(json.dumps({"modules": sorted(sys.modules), "threads": sorted(after - before),
                  "kept": diffphong.memory.kept()}))
""", DIFFPHONG_KEEP_MEMORY="1")
    loaded = {m.split(".")[0] for m in out["modules"]}
    for absent in ("fitting", "data_synth", "diffphong_apps", "matplotlib", "tqdm", "optimistix",
                   "mitsuba"):
        assert absent not in loaded, absent
    assert not [m for m in out["modules"] if "bench" in m or "commands" in m]
    assert not [t for t in out["threads"] if "diffphong" in t]
    assert not out["kept"]  # DIFFPHONG_KEEP_MEMORY=1 is the command line's switch, not import's


def _imports(path: pathlib.Path):
    """(module, names) of every import in a file; a relative import resolved in its package."""
    tree = ast.parse(path.read_text(), str(path))
    package = path.relative_to(ROOT).parts[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                module = ".".join(base + ((node.module,) if node.module else ()))
            else:
                module = node.module or ""
            yield module, [alias.name for alias in node.names]


def _sources(package: str):
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_imports_only_the_layers_below_it(package):
    wrong = []
    for path in _sources(package):
        for module, _ in _imports(path):
            top = module.split(".")[0]
            if top in PACKAGES and top != package and top not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(ROOT)}: {module}")
    assert not wrong, wrong


def test_the_fitter_uses_the_renderers_public_api_only():
    """fitting imports `diffphong` itself (its __init__: the public API), no submodule."""
    wrong = [f"{p.relative_to(ROOT)}: {m}" for p in _sources("fitting")
             for m, _ in _imports(p) if m.startswith("diffphong.")]
    assert not wrong, wrong


@pytest.mark.parametrize("package", PACKAGES + ("examples",))
def test_no_package_imports_another_packages_private_names(package):
    wrong = []
    for path in _sources(package):
        text = path.read_text()
        for module, names in _imports(path):
            top = module.split(".")[0]
            if top not in PACKAGES or top == package:
                continue
            # a private module (diffphong._x) or a private name (from diffphong.x import _y)
            if any(part.startswith("_") and part != "__init__" for part in module.split(".")) \
                    or any(n.startswith("_") for n in names):
                wrong.append(f"{path.relative_to(ROOT)}: from {module} import {names}")
        for other in PACKAGES:
            if other == package:
                continue
            # attribute access such as diffphong.render._run_binned or fitting.batch._rows
            for line_no, line in enumerate(text.splitlines(), 1):
                for token in line.replace("(", " ").replace(")", " ").split():
                    parts = token.split(".")
                    if parts[0] == other and any(p.startswith("_") and not p.startswith("__")
                                                 for p in parts[1:]):
                        wrong.append(f"{path.relative_to(ROOT)}:{line_no}: {token}")
    assert not wrong, wrong


def test_exported_names_exist_and_are_listed():
    import diffphong
    import fitting

    for module in (diffphong, fitting):
        missing = [n for n in module.__all__ if not hasattr(module, n)]
        assert not missing, (module.__name__, missing)


def test_the_command_line_parser_loads_no_jax_and_knows_the_librarys_choices():
    out = _fresh("""
import json, sys
from diffphong_apps import arguments, cli
cli.build_parser()
print(json.dumps({"jax": "jax" in sys.modules, "numpy": "numpy" in sys.modules,
                  "diffphong": "diffphong" in sys.modules}))
""")
    assert out == {"jax": False, "numpy": False, "diffphong": False}
    from data_synth.sampler import MESH_KINDS
    from diffphong.scene import RASTER_MODES, SHADINGS
    from diffphong_apps import arguments
    from diffphong_apps.bench import FAMILIES
    from fitting.solve import SOLVERS

    assert arguments.SHADINGS == SHADINGS and arguments.RASTER_MODES == RASTER_MODES
    assert arguments.SOLVERS == SOLVERS and arguments.MESH_KINDS == MESH_KINDS
    assert arguments.BENCH_FAMILIES == tuple(FAMILIES)


def test_help_is_printed_without_importing_jax():
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "diffphong_apps", "--help"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0 and "fit-batch" in done.stdout
    imported = {line.split("|")[-1].strip().split(".")[0] for line in done.stderr.splitlines()
                if line.startswith("import time:")}
    assert "jax" not in imported and "numpy" not in imported and "diffphong" not in imported


def test_clear_caches_forgets_capacities_counts_and_compiled_programs():
    import diffphong
    from diffphong import caches
    from data_synth.catalogue import peer_sphere

    scene = peer_sphere(1, 24, 20)
    first = diffphong.render(scene)
    key = diffphong.capacity_key(diffphong.canonicalize(scene))
    assert key in caches.CAPACITIES
    diffphong.clear_caches()
    assert not caches.CAPACITIES and not caches.TRACE_COUNTS and not caches.COMPILED
    diffphong.render(scene)  # counted again; JAX's own jit cache still holds the program
    assert key in caches.CAPACITIES and caches.TRACE_COUNTS["render"] == 0
    diffphong.clear_caches(jax_caches=True)
    again = diffphong.render(scene)  # traced (compiled) afresh
    assert caches.TRACE_COUNTS["render"] == 1
    assert (first == again).all()
