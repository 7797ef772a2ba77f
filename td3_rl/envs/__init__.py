"""Tasks: the task table (PyBullet and MuJoCo) and ``make_env`` (TorchRL ``GymEnv`` with the standard transforms)."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {
    **dict.fromkeys(
        ["TASKS", "TaskSpec", "SUITES", "find_task", "make_env", "resolve_env_id", "register_pybullet"], ".tasks"
    ),
    **dict.fromkeys(["render_frame", "check_rendering", "RenderError"], ".render"),
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
