"""`diffphong fit-batch DATASET --free NAMES -o RESULTS [--batch-size B] [--solver S]`.

Fits every problem of a dataset folder, many at once (`fitting.batch`, sharded over every
device; across processes with `--distributed`, see docs/distributed.md). A dataset is:

1. a folder with ``index.json`` whose ``"scenes"`` list holds one object per problem with
   ``"target"`` (an image) and ``"start"`` and/or ``"scene"`` (scene files), paths relative
   to the folder, and optionally ``"name"`` and ``"mask"`` (an image; its first channel
   weighs the pixels). The fit starts from "start" (else from "scene"); where both are
   given, "scene" is the ground truth. `diffphong synth` writes this form, with ``"free"``
   at the top (the default of --free);
2. or any folder of ``X.json`` scene files, each with its target ``X.exr`` (or .hdr, .tif,
   .tiff, .png) next to it, and optionally ``X.truth.json``, the ground-truth scene.

RESULTS gets one fitted scene per problem (``NAME.json``, with its "fit" section and, where
there is a ground truth, "truth_errors") and ``summary.csv`` (written last); the summary is
also printed. Every file is written atomically, and only after every problem is fitted.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import sys

from diffphong.errors import DiffphongError

IMAGE_EXTENSIONS = (".exr", ".hdr", ".tif", ".tiff", ".png")


# ----------------------------------------------------------------------------- the dataset


def _read_json(path: str, what: str):
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise DiffphongError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DiffphongError(f"{path}: cannot read the {what}: {exc}") from None


def read_dataset(folder: str) -> tuple[list[dict], str | None]:
    """The problems of a dataset folder (module doc) as dicts with name, start, target,
    truth (or None), mask (or None), absolute paths; and the index's default free names."""
    if not os.path.isdir(folder):
        raise DiffphongError(f"{folder}: dataset folder not found")
    index_path = os.path.join(folder, "index.json")
    if os.path.exists(index_path):
        return _from_index(folder, index_path)
    entries = []
    for file in sorted(os.listdir(folder)):
        stem, ext = os.path.splitext(file)
        if ext != ".json" or stem.endswith(".truth"):
            continue
        targets = [stem + e for e in IMAGE_EXTENSIONS if os.path.exists(os.path.join(folder, stem + e))]
        if not targets:
            continue
        truth = os.path.join(folder, stem + ".truth.json")
        entries.append({"name": stem, "start": os.path.join(folder, file),
                        "target": os.path.join(folder, targets[0]),
                        "truth": truth if os.path.exists(truth) else None, "mask": None})
    if not entries:
        raise DiffphongError(f"{folder}: no problems found: expected index.json, or X.json scene "
                             f"files each with a target X{'/X'.join(IMAGE_EXTENSIONS)} next to it")
    return entries, None


def _from_index(folder: str, index_path: str):
    index = _read_json(index_path, "dataset index")
    scenes = index.get("scenes") if isinstance(index, dict) else None
    if not isinstance(scenes, list) or not scenes:
        raise DiffphongError(f"{index_path}: scenes: expected a non-empty list of "
                             "{\"start\"/\"scene\", \"target\"} objects")
    entries, seen = [], set()
    for i, e in enumerate(scenes):
        field = f"{index_path}: scenes[{i}]"
        if not isinstance(e, dict) or "target" not in e or not ("start" in e or "scene" in e):
            raise DiffphongError(f"{field}: needs \"target\" and \"start\" or \"scene\"")
        for key in ("target", "start", "scene", "mask", "name"):
            if key in e and not isinstance(e[key], str):
                raise DiffphongError(f"{field}.{key}: expected a string, got {e[key]!r}")
        path = lambda key: os.path.join(folder, e[key]) if e.get(key) else None
        name = e.get("name") or os.path.splitext(os.path.basename(e.get("start") or e["scene"]))[0]
        if not re.fullmatch(r"[\w.\-]+", name) or name in seen or name == "summary":
            raise DiffphongError(f"{field}.name: {name!r} must be unique and made of letters, "
                                 "digits, '.', '-' or '_'")
        seen.add(name)
        entries.append({"name": name, "start": path("start") or path("scene"),
                        "target": path("target"),
                        "truth": path("scene") if e.get("start") and e.get("scene") else None,
                        "mask": path("mask")})
    free = index.get("free") if isinstance(index.get("free"), str) else None
    return entries, free


def _loader(entries):
    def load(i):
        import numpy as np

        from diffphong.images import read_image
        from diffphong.scene import load_scene

        e = entries[i]
        scene = load_scene(e["start"])
        target = read_image(e["target"])
        mask = None if e["mask"] is None else np.asarray(read_image(e["mask"]))[..., 0]
        return scene, target, mask
    return load


def truth_errors(free, theta, truth) -> dict:
    """Per free name, the largest relative error of the fit (unconstrained `theta`) against
    the ground-truth Scene `truth`: |x - t| / |t| per entry for positive quantities,
    |p - t| / |t| for a position (as a vector)."""
    import numpy as np

    from fitting.params import constrained, make_layout, to_theta

    layout = make_layout(free, [truth])
    t = np.asarray(constrained(layout, to_theta(layout, truth)), np.float64)
    x = np.asarray(constrained(layout, np.asarray(theta)), np.float64)
    errors: dict[str, float] = {}
    for u in layout.units:
        d, ref = x[u.offset:u.offset + u.size] - t[u.offset:u.offset + u.size], t[u.offset:u.offset + u.size]
        e = (float(np.max(np.abs(d) / np.maximum(np.abs(ref), 1e-300))) if u.log
             else float(np.linalg.norm(d) / max(float(np.linalg.norm(ref)), 1e-300)))
        errors[u.group] = max(errors.get(u.group, 0.0), e)
    return errors


# ----------------------------------------------------------------------------- the command


def _check_args(args):
    if args.batch_size < 1:
        raise DiffphongError(f"--batch-size: {args.batch_size} must be an integer >= 1")
    if args.limit is not None and args.limit < 1:
        raise DiffphongError(f"--limit: {args.limit} must be an integer >= 1")
    out = os.path.abspath(args.output)
    if os.path.exists(out) and not os.path.isdir(out):
        raise DiffphongError(f"{args.output}: exists and is not a folder")
    if not os.path.isdir(os.path.dirname(out)):
        raise DiffphongError(f"{args.output}: parent folder {os.path.dirname(out)} does not exist")
    if not args.distributed and any(v is not None for v in (args.coordinator, args.num_processes,
                                                             args.process_id)):
        raise DiffphongError("--coordinator/--num-processes/--process-id need --distributed")


def _bar(total, desc, quiet):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="problem", disable=quiet, file=sys.stderr,
                leave=False)


def run(args) -> int:
    _check_args(args)
    if args.distributed:
        from fitting.distributed import initialize

        initialize(args.coordinator, args.num_processes, args.process_id)
    import jax

    from fitting.distributed import fit_distributed
    from diffphong.scene import load_scene

    entries, index_free = read_dataset(args.dataset)
    entries = entries[:args.limit] if args.limit else entries
    free = args.free or index_free
    if not free:
        raise DiffphongError("--free: needed (the dataset has no index.json with \"free\")")
    quiet = args.quiet or jax.process_index() != 0

    def annotate(i, result):
        e = entries[i]
        return {} if e["truth"] is None else {
            "truth_errors": truth_errors(free, result.theta, load_scene(e["truth"]))}

    mine = len(__import__("fitting.distributed", fromlist=["shard_of"]).shard_of(len(entries)))
    with _bar(mine, "load", quiet) as loading, _bar(mine, "fit-batch", quiet) as fitting_bar:
        records = fit_distributed(_loader(entries), len(entries), free,
                                  names=[e["name"] for e in entries], solver=args.solver,
                                  max_steps=args.max_steps, batch_size=args.batch_size,
                                  annotate=annotate, load_progress=loading.update,
                                  progress=fitting_bar.update)
    if records is None:  # not process 0: process 0 writes everything
        return 0
    rows = write_results(args.output, records, free)
    if not args.quiet:
        print(format_table(rows))
        ok = sum(r["result"] == "successful" for r in rows)
        programs = records[0]["fit"].get("programs") if records else None
        compiled = "" if not programs else (
            f"; {programs['size_classes']} mesh size class(es): compiled "
            f"{programs['rasterize']} rasterizing and {programs['solve']} solving program(s)")
        print(f"{ok}/{len(rows)} successful; {len(rows)} fitted scenes and summary.csv in "
              f"{args.output}{compiled}", file=sys.stderr)
    return 0


def write_results(folder: str, records: list[dict], free: str) -> list[dict]:
    """Writes NAME.json per record and summary.csv (last), atomically; returns the rows."""
    from diffphong.atomic import atomic_write_json, atomic_write_text

    os.makedirs(folder, exist_ok=True)
    rows = []
    for rec in records:
        scene = rec["scene"]
        for obj in scene["objects"]:
            if obj["mesh"] and os.path.isabs(obj["mesh"]):
                obj["mesh"] = os.path.relpath(obj["mesh"], os.path.abspath(folder))
        extra = {"fit": rec["fit"]}
        if "truth_errors" in rec:
            extra["truth_errors"] = rec["truth_errors"]
        atomic_write_json(os.path.join(folder, rec["name"] + ".json"), dict(scene, **extra))
        fit = rec["fit"]
        row = {"name": rec["name"], "result": fit["result"], "iterations": fit["iterations"],
               "residual": fit["residual"], "start_residual": fit["start_residual"]}
        for name, err in rec.get("truth_errors", {}).items():
            row[f"rel_err_{name}"] = err
        if "truth_errors" in rec:
            row["max_rel_err"] = max(rec["truth_errors"].values())
        rows.append(row)
    columns = list(dict.fromkeys(k for r in rows for k in r))
    table = io.StringIO()
    writer = csv.DictWriter(table, columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(os.path.join(folder, "summary.csv"), table.getvalue())
    return rows


def format_table(rows: list[dict]) -> str:
    columns = list(dict.fromkeys(k for r in rows for k in r))
    cell = lambda v: (f"{v:.3g}" if isinstance(v, float) and math.isfinite(v) else str(v))
    cells = [columns] + [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(row[j]) for row in cells) for j in range(len(columns))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells)
