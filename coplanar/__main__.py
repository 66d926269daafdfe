import sys

from coplanar.cli import main

sys.exit(main())
