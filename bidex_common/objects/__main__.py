"""``python -m bidex_common.objects [--write-manifest] [--build-all]``."""

from .library import _main

_main()
