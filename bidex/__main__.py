import sys

from bidex.cli import main

sys.exit(main())
