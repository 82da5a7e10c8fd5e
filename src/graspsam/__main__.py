import sys

from graspsam.apps.cli import main

sys.exit(main())
