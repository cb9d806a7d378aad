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

    def true(self, what: str, holds: bool) -> None:
        """A yes/no claim; `what` is phrased as a question ending in "?"."""
        self.items.append((what, float(bool(holds)), 1.0, bool(holds)))

    def report(self) -> bool:
        print("checks:")
        for what, value, limit, holds in self.items:
            claim = what if (value, limit) in ((0.0, 1.0), (1.0, 1.0)) and what.endswith("?") \
                else f"{what}: {value:.3g} <= {limit:.3g}"
            print(f"  [{'ok' if holds else 'FAILED'}] {claim}")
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


def setup_path() -> None:
    """Puts the repository root first on sys.path, so that an example runs from a checkout
    whether or not the package is installed."""
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if root not in sys.path:
        sys.path.insert(1, root)


def mitsuba_missing() -> dict | None:
    """None where Mitsuba 3 runs here; else, having said why, the result an example returns
    without it (one failed check)."""
    from diffphong.mitsuba import MitsubaUnavailable, import_mitsuba

    try:
        import_mitsuba()
    except MitsubaUnavailable as exc:
        print(f"this example needs Mitsuba 3: {exc}")
        return {"checks": [("is Mitsuba 3 available?", 0.0, 1.0, False)], "ok": False,
                "figure": None, "unavailable": str(exc)}
    return None


def image_row(images, titles, path: str, scale: float = 2.2) -> None:
    """Writes linear images side by side with titles as one PNG."""
    image_grid(images, titles, path, columns=len(images), scale=scale)

def image_grid(images, titles, path: str, columns: int, scale: float = 2.2) -> None:
    """Writes linear images with titles as one PNG, `columns` to a row."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = -(-len(images) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(scale * columns, (scale + 0.3) * rows),
                             dpi=100, squeeze=False, layout="constrained")
    for ax in axes.ravel():
        ax.axis("off")
    for ax, image, title in zip(axes.ravel(), images, titles):
        ax.imshow(srgb(image), interpolation="nearest")
        ax.set_title(title, fontsize=8)
    save_figure(fig, path)
    plt.close(fig)


def table(names, truth: dict, fitted: dict, errors: dict) -> float:
    """Prints truth, fitted value, standard error and relative error per parameter;
    returns the largest relative error (of a parameter's vector, |fit - truth| / |truth|)."""
    print(f"{'parameter':<16} {'truth':>24} {'fitted':>24} {'std. error':>10} {'rel. error':>10}")
    worst = 0.0
    for name in names:
        t, f = np.asarray(truth[name], float), np.asarray(fitted[name], float)
        se = errors.get(name)
        se_text = se if isinstance(se, str) else f"{float(np.max(se)):.1e}"
        rel = relative_error(f, t)
        worst = max(worst, rel)
        fmt = lambda x: np.array2string(np.atleast_1d(x), precision=4, separator=",")  # noqa: E731
        print(f"{name:<16} {fmt(t):>24} {fmt(f):>24} {se_text:>10} {rel:>10.1e}")
    return worst
