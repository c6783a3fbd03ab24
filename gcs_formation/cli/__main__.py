"""`python -m gcs_formation.cli`: the same command line as `gcs-formation`."""

import sys

from gcs_formation.cli.main import main

sys.exit(main())
