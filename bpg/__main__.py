import sys

from bpg.cli import main

sys.exit(main())
