import sys

from lmpcc.cli import main

sys.exit(main())
