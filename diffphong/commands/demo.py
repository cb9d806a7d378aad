"""`diffphong demo [--out DIR] [--quick] [--seed S] [--noise SIGMA]`."""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("--out", default="diffphong-demo",
                   help="output folder for images, plots and scenes (default diffphong-demo)")
    p.add_argument("--quick", action="store_true", help="a 64x64 image: a few seconds")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation (default 0)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="Gaussian noise sigma added to the target (default 0: exact recovery)")
    p.add_argument("--picture", help="also copy the summary picture here (e.g. docs/images/demo.png)")


def run(args) -> int:
    from ..demo import main

    return main(args.out, args.quick, args.seed, args.noise, args.picture)
