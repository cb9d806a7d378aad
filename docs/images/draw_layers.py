"""Draws docs/images/layers.png: diffphong's packages as layers, each arrow an import.

Run from anywhere: `python docs/images/draw_layers.py` (matplotlib only).
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "layers.png")

# name, (x, y, width, height) in figure units, fill colour, title line, module lines
BOXES = {
    "apps": ((0.6, 7.3, 12.8, 2.2), "#fde2c4", "diffphong_apps/   the applications",
             ["cli.py (the diffphong command)   commands/ (render, fit, fit-batch, synth,",
              "gradcheck, bench, demo)   demo.py   bench/ (every benchmark family)"]),
    "fitting": ((0.6, 3.7, 7.1, 2.9), "#d6e8f7", "fitting/   the fitter",
                ["params  objective  solve  uncertainty",
                 "linalg  adam  fitter (fit)  result",
                 "batch (fit_batch)  batch_padding",
                 "batch_prepare  batch_report  distributed"]),
    "synth": ((8.6, 3.7, 4.8, 2.9), "#dcefd9", "data_synth/",
              ["procedural meshes, scenes:",
               "meshes  sampler  dataset",
               "catalogue: the scenes that",
               "tests, bench, demo share"]),
    "renderer": ((0.6, 0.3, 12.8, 2.6), "#ece4f5", "diffphong/   the renderer library",
                 ["steps 1-8: camera  clip  raster  shading  blend    composition: render",
                  "scene  mesh  images  binning  caches  programs  numerics",
                  "validate  errors  atomic  memory  gradcheck"]),
}

# "from imports to"; start and end points on the boxes' edges
ARROWS = [
    ("apps", "fitting", (4.15, 7.3), (4.15, 6.6)),
    ("apps", "synth", (11.0, 7.3), (11.0, 6.6)),
    ("apps", "renderer", (8.15, 7.3), (8.15, 2.9)),
    ("fitting", "renderer", (4.15, 3.7), (4.15, 2.9)),
    ("synth", "renderer", (11.0, 3.7), (11.0, 2.9)),
]


def draw(path: str = OUT) -> str:
    fig, ax = plt.subplots(figsize=(9.0, 6.9), dpi=130)
    ax.set_xlim(0, 14)
    ax.set_ylim(-0.5, 10.2)
    ax.axis("off")
    for (x, y, w, h), colour, title, lines in BOXES.values():
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.15",
                                    facecolor=colour, edgecolor="#333333", linewidth=1.2))
        ax.text(x + 0.25, y + h - 0.3, title, ha="left", va="top", fontsize=11.5,
                fontweight="bold", family="monospace")
        for i, line in enumerate(lines):
            ax.text(x + 0.25, y + h - 0.95 - 0.5 * i, line, ha="left", va="top", fontsize=8.6,
                    family="monospace", color="#222222")
    for _, _, start, end in ARROWS:
        ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=16,
                                     linewidth=1.6, color="#444444", zorder=3))
    ax.text(7.0, 10.05, "Layers of diffphong: each arrow points from a package to one it imports",
            ha="center", va="top", fontsize=11)
    ax.text(7.0, -0.15, "import diffphong loads none of the layers above it",
            ha="center", va="top", fontsize=9, style="italic", color="#444444")
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1, facecolor="white")
    plt.close(fig)
    return path


if __name__ == "__main__":
    print(draw())
