"""`python -m diffphong_apps`: the same as the `diffphong` command."""

from . import main

raise SystemExit(main())
