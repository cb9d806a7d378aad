"""`python -m diffphong`: the same as the `diffphong` command (see diffphong_cli.py)."""

import os
import sys

if "TF_CPP_MIN_LOG_LEVEL" not in os.environ:
    # jaxlib is already loaded by `import diffphong`; its C++ log level is fixed at load time,
    # so start once more with the level set (see diffphong_cli.py for why).
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    os.execv(sys.executable, [sys.executable, "-m", "diffphong", *sys.argv[1:]])

from .cli import main  # noqa: E402

raise SystemExit(main())
