"""`diffphong demo [--out DIR] [--quick] [--seed S] [--noise SIGMA]`."""

from __future__ import annotations


def run(args) -> int:
    from ..demo import main

    return main(args.out, args.quick, args.seed, args.noise, args.picture)
