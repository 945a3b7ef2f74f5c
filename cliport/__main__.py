import sys

from cliport.cli import main

sys.exit(main())
