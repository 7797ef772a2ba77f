"""Export a trained actor as a file that runs without td3_rl or TorchRL.

:func:`export_policy` writes the actor (``observation -> action``, scaled to the action
bounds), behind a float32 cast and the policy's carried observation transforms, as a
``torch.export`` program (``.pt2``) or TorchScript. It takes ``[batch, obs_dim]`` floats of
any precision (one observation: ``program(obs[None])[0]``) and returns ``[batch, act_dim]``.
The file carries a JSON note (:data:`METADATA`, :func:`read_metadata`): task, step, sizes,
bounds, input and transforms.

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
    >>> program(torch.from_numpy(obs.astype(np.float64))).dtype  # float64 in: cast first
    torch.float32
    >>> program(torch.from_numpy(obs[0]))  # one observation: obs[None]
    Traceback (most recent call last):
    ...
    RuntimeError: Unexpected number of dimensions in input at *args[0].shape (expected torch.Size([s...
"""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential

from td3_rl.run_folder.atomic import atomic_write
from td3_rl.trainers.policy import Policy, action_key

__all__ = ["FORMATS", "METADATA", "export_policy", "read_metadata"]

FORMATS = ("export", "torchscript")
METADATA = "td3_rl.json"  # the extra file holding the policy's description


class _ActionOf(torch.nn.Module):
    """A TensorDict module that is not one network (a ``TensorDictSequential``) as a network:
    observations in, its action (:func:`~td3_rl.trainers.policy.action_key`) out, called with
    keyword tensors as ``torch.export`` takes it."""

    def __init__(self, module: TensorDictModuleBase) -> None:
        super().__init__()
        self.module = module
        (self.in_key,) = module.in_keys
        self.index = list(module.out_keys).index(action_key(module))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.module(**{self.in_key: obs})  # a tuple when the module writes several keys
        return out[self.index] if isinstance(out, tuple) else out


def _network(module: TensorDictModuleBase, format: str) -> torch.nn.Module:
    """The plain network of the actor, or the actor called on tensors where it is several."""
    if isinstance(module, TensorDictModule) and not isinstance(module, TensorDictSequential):
        return module.module
    if format != "export":
        raise ValueError(
            f"a {type(module).__name__} actor exports with format='export' only (TorchScript cannot trace "
            "a TensorDict module)"
        )
    return _ActionOf(module)


class _Program(torch.nn.Module):
    """What the file holds: float32 cast, the env's observation transforms (if carried), the actor."""

    def __init__(self, net: torch.nn.Module, transform: torch.nn.Module | None) -> None:
        super().__init__()
        self.net = net
        self.transform = transform

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # A copy into float32, not obs.to(): torch.export records .to() of its float32 example as a
        # dtype assertion, which would refuse float64 instead of casting it.
        x = torch.empty_like(obs, dtype=torch.float32).copy_(obs)
        if self.transform is not None:
            x = self.transform(x)
        return self.net(x)


def _metadata(policy: Policy, fmt: str) -> dict[str, Any]:
    transform = policy.observation_transform
    return {
        "format": fmt,
        "task": policy.config.task,
        "step": policy.step,
        "checkpoint": None if policy.path is None else str(policy.path),
        "env_builder": policy.env_builder,
        "obs_dim": policy.obs_dim,
        "act_dim": policy.act_dim,
        "action_low": policy.action_low.tolist(),
        "action_high": policy.action_high.tolist(),
        "input": f"{policy.input} (any float dtype, cast to float32; one observation: obs[None])",
        # the env transforms the program applies; None: unknown (a create_env_fn run exported without its env)
        "transforms": transform.descriptions if transform is not None else ([] if policy.transforms_known else None),
        "output": f"float32 actions [batch, {policy.act_dim}]",
    }


def export_policy(policy: Policy, path: str | Path, *, format: str = "export") -> Path:
    """Write ``policy``'s actor network to ``path`` (atomically, on the CPU); returns ``path``.

    ``format`` is ``"export"`` (load with ``torch.export.load(path).module()``) or
    ``"torchscript"`` (``torch.jit.load(path)``). A ``TypeError`` for anything but a
    :class:`~td3_rl.trainers.policy.Policy`, a ``ValueError`` for another format.
    """
    if not isinstance(policy, Policy):
        raise TypeError(f"export_policy takes a Policy (td3_rl.load_policy(run)), got {type(policy).__name__}")
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    if not policy.transforms_known:
        warnings.warn(f"the exported program takes {policy.input}", UserWarning, stacklevel=2)
    transform = copy.deepcopy(policy.observation_transform)
    # the plain nn.Module inside the TensorDictModule, behind the cast and the env's transforms
    net = _Program(copy.deepcopy(_network(policy.module, format)), transform).cpu().eval()
    for p in net.parameters():
        p.requires_grad_(False)
    example = torch.zeros(2, policy.obs_dim)
    note = json.dumps(_metadata(policy, format))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if format == "export":
        batch = torch.export.Dim("batch", min=1)
        program = torch.export.export(net, (example,), dynamic_shapes=({0: batch},))
        # Without example inputs, the loaded module checks each call's shape in a pre-hook that
        # names the expected and the given shape; with them, it runs a generated guard that
        # fails on an unbatched [obs_dim] observation with a bare IndexError.
        program.example_inputs = None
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
    """The JSON note :func:`export_policy` stored in an exported file (either format);
    ``ValueError`` if it holds none."""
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
