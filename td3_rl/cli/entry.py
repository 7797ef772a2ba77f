"""The ``td3-rl`` console script: Ctrl-C while torch and TorchRL load (seconds) ends quietly.

The command's module imports them at its top, so an interrupt there would otherwise print a
traceback from inside torch; once loaded, :func:`td3_rl.cli.app.main` handles interrupts itself.
"""

from __future__ import annotations

import sys

from td3_rl.run_folder.signals import restore_default_sigint

__all__ = ["main"]


def main() -> int:
    """Load the command and run it; exit code 130 when interrupted while loading."""
    restore_default_sigint()  # a parent that ignored SIGINT (`cmd &`) must not make Ctrl-C a no-op here
    try:
        from td3_rl.cli.app import main as run_command
    except KeyboardInterrupt:
        print("td3-rl: interrupted while starting; nothing was written", file=sys.stderr)
        return 130
    return run_command()
