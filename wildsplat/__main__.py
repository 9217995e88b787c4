import sys

from wildsplat.cli import main

sys.exit(main())
