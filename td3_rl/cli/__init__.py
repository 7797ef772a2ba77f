"""The ``td3-rl`` command and experiment tooling: recipes' command line, sweeps,
tables and plots."""

from td3_rl._fast.mkl_kernels import use_avx2_kernels
from td3_rl._lazy import lazy_exports

# Before anything here imports torch: the choice of MKL's kernels is made as MKL loads.
use_avx2_kernels()

_EXPORTS = {
    "main": ".app",
    "run_recipe": ".app",
    "build_parser": ".app",
    "register_subcommand": ".app",
    "CommandError": ".options",
    "add_config_arguments": ".options",
    "config_from_args": ".options",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
