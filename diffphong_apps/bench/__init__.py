"""`diffphong bench`: the benchmark families, one module each.

run_benchmarks(names, quick, out) runs the named families (all by default), prints each table,
and writes OUT/bench.md (machine, versions, date, command and every table), one CSV per table,
OUT/machine.json and the PNG plots. Every number is measured in this run.
"""

from __future__ import annotations

import importlib
import os
import sys

from .common import Table, machine_info

#: family name -> module (in the order they run)
FAMILIES = {
    "speed_error": "speed_error",
    "scaling": "scaling",
    "model": "model",
    "mitsuba": "mitsuba_side",
    "profile": "profile",
    "ops": "ops",
    "fitting": "fitting_family",
    "mitsuba_fit": "mitsuba_fit",
    "sizes": "sizes",
    "fit_target": "fit_target",
    "shadows": "shadows_family",
    "textures": "textures_family",
}


def family(name: str):
    return importlib.import_module(f"{__name__}.{FAMILIES[name]}")


def machine_markdown(info: dict) -> str:
    rows = [f"- command: `{info['command']}`", f"- date: {info['date']}",
            f"- machine: {info['cpu']}, {info['cores']} cores, {info['ram_gib']} GiB RAM "
            f"(load average at start: {info['load_average_at_start']})",
            "- versions: " + ", ".join(f"{k} {info[k]}" for k in
                                      ("python", "jax", "jaxlib", "numpy", "equinox",
                                       "optimistix", "optax", "mitsuba", "drjit"))]
    if "freed memory kept (diffphong.memory)" in info:
        rows.append("- freed memory kept for reuse (diffphong.memory): "
                    + ("yes" if info["freed memory kept (diffphong.memory)"] else "no"))
    return "\n".join(rows)


def run_benchmarks(names: list[str] | None, quick: bool, out: str, stream=sys.stdout) -> list[Table]:
    from diffphong.atomic import atomic_write_json, atomic_write_text

    names = list(FAMILIES) if not names else names
    os.makedirs(out, exist_ok=True)
    info = machine_info()
    info["quick"] = quick
    atomic_write_json(os.path.join(out, "machine.json"), info)
    tables, plots = [], []
    from diffphong import clear_caches
    for name in names:
        module = family(name)
        # Capacities only grow within a process (diffphong.caches); a family that ran a wide
        # soft sigma must not leave the next one sorting oversized pair lists.
        clear_caches()
        found = module.run(quick)
        for table in found:
            stream.write(table.to_markdown() + "\n")
            stream.flush()
            atomic_write_text(os.path.join(out, f"{table.name}.csv"), table.to_csv())
        if hasattr(module, "plot"):
            plots += module.plot(found, out)
        tables += found
    body = ["# diffphong bench" + (" (quick)" if quick else ""), "", machine_markdown(info), ""]
    body += [t.to_markdown() for t in tables]
    body += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in plots]
    atomic_write_text(os.path.join(out, "bench.md"), "\n".join(body) + "\n")
    return tables
