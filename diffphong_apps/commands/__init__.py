"""One module per command of `diffphong`: `add_arguments(parser)` and `run(args) -> int`."""
