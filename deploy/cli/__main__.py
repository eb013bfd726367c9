"""``python -m deploy.cli``: the ``lcdm`` command line."""

import sys

from deploy.cli.main import main

sys.exit(main())
