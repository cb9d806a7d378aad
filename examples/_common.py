"""What every example shares: `--quick` / `--out`, claims checked and printed, figures saved.

Each example's `main(argv)` returns a dict of what it measured, with "checks": a list of
(what, value, limit, holds) that the script prints and the tests assert.
"""

from __future__ import annotations

import argparse
import os

import numpy as np


def parse(description: str, argv, default_out: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help="small settings (seconds)")
    parser.add_argument("--out", default=os.path.join("out", default_out),
                        help=f"output folder (default out/{default_out})")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    return args


class Checks:
    """Claims an example makes about its numbers: `below(what, value, limit)` records one."""

    def __init__(self):
        self.items: list[tuple[str, float, float, bool]] = []

    def below(self, what: str, value: float, limit: float) -> None:
        self.items.append((what, float(value), float(limit), bool(value <= limit)))

    def report(self) -> bool:
        for what, value, limit, holds in self.items:
            print(f"  [{'ok' if holds else 'FAILED'}] {what}: {value:.3g} <= {limit:.3g}")
        return all(item[3] for item in self.items)


def save_figure(fig, path: str) -> None:
    """Saves a matplotlib figure atomically (never a half-written file)."""
    from diffphong.atomic import atomic_path

    with atomic_path(path) as temporary:
        fig.savefig(temporary, dpi=fig.dpi, format=os.path.splitext(path)[1][1:])


def srgb(image) -> np.ndarray:
    """Linear RGB to displayable sRGB in [0, 1] (as PNG files hold it)."""
    from diffphong.images import srgb_encode

    return srgb_encode(np.clip(np.asarray(image, dtype=np.float64), 0.0, 1.0))


def relative_error(value, truth) -> float:
    value, truth = np.asarray(value, float), np.asarray(truth, float)
    return float(np.linalg.norm(value - truth) / max(np.linalg.norm(truth), 1e-12))
