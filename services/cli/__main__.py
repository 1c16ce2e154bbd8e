"""``python -m services.cli``: the ``lubtwin`` command."""

import sys

from services.cli.main import main

sys.exit(main())
