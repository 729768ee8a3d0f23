import sys

from uscald.cli import main

sys.exit(main())
