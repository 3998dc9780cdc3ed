import sys

from avrig.cli import main

sys.exit(main())
