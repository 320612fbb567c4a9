import sys

from funcbin.cli import main

sys.exit(main())
