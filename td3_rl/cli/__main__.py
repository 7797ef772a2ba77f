"""``python -m td3_rl.cli`` runs the ``td3-rl`` command."""

import sys

from td3_rl.cli.entry import main

sys.exit(main())
