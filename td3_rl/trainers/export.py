"""Export a trained actor as a file that runs without td3_rl or TorchRL.

:func:`export_policy` writes the actor network (``observation -> action``, the
tanh output already scaled to the action bounds) as a ``torch.export`` program
(``.pt2``, the default) or as TorchScript (``torch.jit.trace``; deprecated by
PyTorch, kept for runtimes that still load it). Both take a float32 batch
``[batch, obs_dim]`` (any batch size >= 1) and return ``[batch, act_dim]``; the
file carries a JSON note of the task, step, sizes and bounds (:data:`METADATA`).

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from torchrl.data import Bounded
    >>> from td3_rl.modules.networks import make_actor
    >>> from td3_rl.trainers.config import TD3Config
    >>> from td3_rl.trainers.policy import Policy
    >>> spec = Bounded(-2.0, 2.0, shape=(1,))
    >>> policy = Policy(make_actor(spec, 3, hidden_sizes=(8,)), TD3Config(task="Pendulum-v1"),
    ...                 obs_dim=3, action_low=spec.space.low, action_high=spec.space.high)
    >>> path = export_policy(policy, Path(tempfile.mkdtemp()) / "actor.pt2")
    >>> program = torch.export.load(str(path)).module()
    >>> obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    >>> bool(np.allclose(program(torch.from_numpy(obs)).numpy(), policy.predict(obs), atol=1e-6))
    True
    >>> read_metadata(path)["obs_dim"]
    3
"""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path
from typing import Any

import torch

from td3_rl.run_folder.atomic import atomic_write
from td3_rl.trainers.policy import Policy

__all__ = ["FORMATS", "METADATA", "export_policy", "read_metadata"]

FORMATS = ("export", "torchscript")
METADATA = "td3_rl.json"  # the extra file holding the policy's description


def _metadata(policy: Policy, fmt: str) -> dict[str, Any]:
    return {
        "format": fmt,
        "task": policy.config.task,
        "step": policy.step,
        "checkpoint": None if policy.path is None else str(policy.path),
        "obs_dim": policy.obs_dim,
        "act_dim": policy.act_dim,
        "action_low": policy.action_low.tolist(),
        "action_high": policy.action_high.tolist(),
        "input": f"float32 observations [batch, {policy.obs_dim}]",
        "output": f"float32 actions [batch, {policy.act_dim}]",
    }


def export_policy(policy: Policy, path: str | Path, *, format: str = "export") -> Path:
    """Write ``policy``'s actor network to ``path`` (atomically), on the CPU.

    Args:
        policy: from :func:`~td3_rl.trainers.policy.load_policy`.
        path: the file to write (``actor.pt2``; ``actor.ts`` for TorchScript, by convention).
        format: ``"export"`` (``torch.export``; load with ``torch.export.load(path).module()``)
            or ``"torchscript"`` (load with ``torch.jit.load(path)``).

    Returns:
        The path written.

    Raises:
        ValueError: an unknown format.
    """
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    net = copy.deepcopy(policy.module.module).cpu().eval()  # the plain nn.Module inside the TensorDictModule
    for p in net.parameters():
        p.requires_grad_(False)
    example = torch.zeros(2, policy.obs_dim)
    note = json.dumps(_metadata(policy, format))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if format == "export":
        batch = torch.export.Dim("batch", min=1)
        program = torch.export.export(net, (example,), dynamic_shapes=({0: batch},))
        with atomic_write(path) as f:
            torch.export.save(program, f, extra_files={METADATA: note})
    else:
        with warnings.catch_warnings():  # the user asked for TorchScript: PyTorch's deprecation notice is noise here
            warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated", category=FutureWarning)
            traced = torch.jit.trace(net, example)
            with atomic_write(path) as f:
                torch.jit.save(traced, f, _extra_files={METADATA: note})
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The JSON note :func:`export_policy` stored in an exported file (either format).

    Raises:
        ValueError: the file holds no such note (not written by :func:`export_policy`).
    """
    path = Path(path)
    extra = {METADATA: ""}
    try:
        torch.export.load(str(path), extra_files=extra)
    except Exception:  # not a torch.export archive: try TorchScript
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated", category=FutureWarning)
            torch.jit.load(str(path), _extra_files=extra)
    if not extra[METADATA]:
        raise ValueError(f"{path} holds no {METADATA}: it was not written by td3_rl's export_policy")
    return json.loads(extra[METADATA])
