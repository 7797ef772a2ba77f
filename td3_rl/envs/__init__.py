"""Tasks: the task table (PyBullet and MuJoCo) and ``make_env`` (TorchRL ``GymEnv`` with the standard transforms)."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {
    "TASKS": ".tasks",
    "TaskSpec": ".tasks",
    "SUITES": ".tasks",
    "find_task": ".tasks",
    "make_env": ".tasks",
    "resolve_env_id": ".tasks",
    "register_pybullet": ".tasks",
    "render_frame": ".tasks",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
