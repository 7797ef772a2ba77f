"""Run-folder safety: one writer per folder, atomic writes, graceful stops, folder state.

* :mod:`~td3_rl.run_folder.lock` - :class:`RunLock`, the one lock of a run or sweep folder;
* :mod:`~td3_rl.run_folder.atomic` - :func:`atomic_write`, files replaced whole or not at all;
* :mod:`~td3_rl.run_folder.signals` - :class:`GracefulStop`, SIGINT/SIGTERM at a batch boundary;
* :mod:`~td3_rl.run_folder.state` - what a run folder holds, and clearing it for a fresh start;
* :mod:`~td3_rl.run_folder.csv_rows` - dropping the CSV rows logged after the checkpoint a run resumes from;
* :mod:`~td3_rl.run_folder.checkpoint_files` - the checkpoint files' names, found without importing torch.
"""

from td3_rl._lazy import lazy_exports

_EXPORTS = {
    **dict.fromkeys(["LOCK_FILE", "RunLock", "RunLockedError", "lock_holder"], ".lock"),
    **dict.fromkeys(["atomic_write", "write_text_atomic", "write_json_atomic", "remove_temp_files"], ".atomic"),
    **dict.fromkeys(["GracefulStop", "restore_default_sigint"], ".signals"),
    **dict.fromkeys(["RunFolderError", "folder_state", "clear_outputs", "check_writable_folder"], ".state"),
    "truncate_csv": ".csv_rows",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
