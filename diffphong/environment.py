"""On/off switches that diffphong reads from the environment.

One parser for all of them (`DIFFPHONG_PROGRAM_CACHE`, `DIFFPHONG_KEEP_MEMORY`), so that
each accepts the same words, and a word that means neither is an error that names the
variable instead of silently counting as the default. No JAX import: `diffphong.memory`
reads its switch before JAX loads.
"""

from __future__ import annotations

import os

from .errors import DiffphongError

ON = ("1", "on", "true", "yes")
OFF = ("0", "off", "false", "no")


def flag(name: str, default: bool) -> bool:
    """The switch `name`: `default` when unset or empty, else one of ON or OFF (any case)."""
    raw = os.environ.get(name, "")
    value = raw.strip().lower()
    if not value:
        return default
    if value in ON:
        return True
    if value in OFF:
        return False
    raise DiffphongError(f"environment variable {name}={raw!r}: not an on/off switch; "
                         f"allowed: {', '.join(ON)} (on) or {', '.join(OFF)} (off)")
