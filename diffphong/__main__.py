"""`python -m diffphong`: the same as the `diffphong` command (see diffphong_cli.py)."""

import os
import sys

if os.environ.get("_DIFFPHONG_LOG_LEVEL_SET") != "1":
    # jaxlib is already loaded by `import diffphong` (and jax sets its own default log level
    # then); the C++ log level is fixed at load time, so start once more with it set first
    # (see diffphong_cli.py for why).
    os.environ["_DIFFPHONG_LOG_LEVEL_SET"] = "1"
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    os.execv(sys.executable, [sys.executable, "-m", "diffphong", *sys.argv[1:]])

from .cli import main  # noqa: E402

raise SystemExit(main())
