"""Run a peer's single-file TD3 script under the training benchmark's protocol, unedited.

``bench_train.py`` runs CleanRL's and LeanRL's scripts through this module, one process
per run::

    python benchmarks/peer_runner.py SCRIPT --threads 2 --hidden 400 300 -- SCRIPT_ARGS...

Before the script runs (``runpy.run_path(SCRIPT, run_name="__main__")`` with
``sys.argv = [SCRIPT, *SCRIPT_ARGS]``), this process:

1. sets torch's intra-op threads (``--threads``);
2. imports ``pybullet_envs_gymnasium``, which registers the Bullet tasks with gymnasium;
3. resizes the hidden layers: the peers build 256-256 MLPs, the protocol is
   ``--hidden H1 H2``. Every ``torch.nn.Linear`` built while the script runs goes
   through ``map_sizes``: ``Linear(n, 256)`` becomes ``Linear(n, H1)`` (first layer),
   ``Linear(256, 256)`` becomes ``Linear(H1, H2)`` (second) and ``Linear(256, m)``
   becomes ``Linear(H2, m)`` (output); any other layer is left alone. Each resized
   layer's weight shape is checked as it is built, and after the run
   ``check_resized`` requires all three kinds and no width of 256 left;
4. puts a stub ``wandb`` module in ``sys.modules``: LeanRL calls ``wandb.init`` and
   ``wandb.log`` unconditionally, the benchmark tracks nothing;
5. gives the script gymnasium 0.29's vector API, which both peers are written for:
   ``gymnasium.vector.SyncVectorEnv`` resets a finished sub-environment within the
   same ``step`` and reports ``final_observation`` / ``final_info`` as arrays with one
   entry per sub-environment (``LegacySyncVectorEnv``). On gymnasium 1.x the default
   resets at the next step and reports neither, so CleanRL's truncation handling would
   raise ``KeyError`` at the first time limit;
6. gives ``TensorDictBase.to_module`` the default LeanRL is written for,
   ``preserve_module_state=False`` (tensordict's historical behavior: a leaf that is not
   a ``Parameter`` replaces the module's attribute as it is). From tensordict 0.15 the
   default keeps a parameter slot a ``Parameter`` that requires gradients, so LeanRL's
   ``from_module(actor).data.to_module(actor_detach)`` gives a policy whose actions
   require gradients, and its ``actions.cpu().numpy()`` raises.

With ``--time-from N``, the vector env's ``step`` also keeps a :class:`StepClock`: the
rate of the env steps after the N-th, timed inside the process, so that start-up, the
random phase and LeanRL's compilation (at its first updates, before N when N is past
them) stay out of it, as they do of td3_rl's own in-process rate.

The last line on stdout is ``PEER_RESULT {json}``: the layers built (peer sizes and
built sizes), the process's peak RSS and, with ``--time-from``, ``steps_per_s``.
"""

from __future__ import annotations

import argparse
import json
import resource
import runpy
import sys
import time
import types
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PEER_WIDTH = 256  # the hidden width the peers' scripts are written with


def map_sizes(in_features: int, out_features: int, hidden: tuple[int, int]) -> tuple[int, int]:
    """The ``(in, out)`` a peer's ``Linear(in_features, out_features)`` is built with.

    Example:
        >>> [map_sizes(i, o, (400, 300)) for i, o in [(26, 256), (256, 256), (256, 1), (32, 6)]]
        [(26, 400), (400, 300), (300, 1), (32, 6)]
    """
    h1, h2 = hidden
    if in_features == PEER_WIDTH and out_features == PEER_WIDTH:
        return h1, h2
    if out_features == PEER_WIDTH:
        return in_features, h1
    if in_features == PEER_WIDTH:
        return h2, out_features
    return in_features, out_features


@contextmanager
def resized_linear(hidden: tuple[int, int]) -> Iterator[list[dict[str, list[int]]]]:
    """``torch.nn.Linear`` built through ``map_sizes`` inside the block; yields the layers built."""
    from torch import nn

    built: list[dict[str, list[int]]] = []
    original = nn.Linear.__init__

    def __init__(self, in_features, out_features, *args, **kwargs):
        peer = (int(in_features), int(out_features))
        n_in, n_out = map_sizes(*peer, hidden)
        original(self, n_in, n_out, *args, **kwargs)
        if tuple(self.weight.shape) != (n_out, n_in):
            raise AssertionError(f"Linear{peer} was built with weight {tuple(self.weight.shape)}, not {(n_out, n_in)}")
        built.append({"peer": list(peer), "built": [n_in, n_out]})

    nn.Linear.__init__ = __init__
    try:
        yield built
    finally:
        nn.Linear.__init__ = original


def check_resized(built: list[dict[str, list[int]]], hidden: tuple[int, int]) -> None:
    """Raise unless the layers include a first, a second and an output layer of ``hidden``
    and none is still ``PEER_WIDTH`` wide."""
    h1, h2 = hidden
    shapes = [tuple(layer["built"]) for layer in built]
    kinds = {
        "first (n, H1)": any(o == h1 and i not in (h1, h2) for i, o in shapes),
        "second (H1, H2)": (h1, h2) in shapes,
        "output (H2, m)": any(i == h2 and o not in (h1, h2) for i, o in shapes),
    }
    missing = [kind for kind, seen in kinds.items() if not seen]
    if missing:
        raise AssertionError(f"the script built no {', '.join(missing)} layer of hidden {hidden}: {shapes}")
    if PEER_WIDTH not in hidden and any(PEER_WIDTH in s for s in shapes):
        raise AssertionError(f"a layer still {PEER_WIDTH} wide: {shapes}")


def stub_wandb() -> types.ModuleType:
    """A ``wandb`` module whose calls do nothing (no tracking, no files, no network)."""
    mod = types.ModuleType("wandb")
    mod.__doc__ = "Stub installed by benchmarks/peer_runner.py: tracking is off."
    for name in ("init", "log", "finish", "watch", "save", "define_metric"):
        setattr(mod, name, lambda *args, **kwargs: None)
    sys.modules["wandb"] = mod
    return mod


def _unbatch(info: dict, i: int) -> dict:
    """Sub-environment ``i``'s entries of a batched gymnasium 1.x info dict."""
    out = {}
    for key, value in info.items():
        if key.startswith("_"):
            continue
        mask = info.get("_" + key)
        if mask is not None and not mask[i]:
            continue
        out[key] = _unbatch(value, i) if isinstance(value, dict) else value[i]
    return out


def legacy_final_infos(infos: dict, num_envs: int) -> dict:
    """gymnasium 1.x's same-step ``final_obs`` / ``final_info`` as gymnasium 0.29 reported them.

    Example:
        >>> import numpy as np
        >>> infos = {"final_obs": np.array([[1.0], [2.0]]), "_final_obs": np.array([False, True]),
        ...          "final_info": {"episode": {"r": np.array([0.0, 5.0]), "_r": np.array([False, True])},
        ...                         "_episode": np.array([False, True])},
        ...          "_final_info": np.array([False, True])}
        >>> out = legacy_final_infos(infos, 2)
        >>> out["final_observation"][1].tolist(), out["final_info"][1]["episode"]["r"].item(), out["final_info"][0]
        ([2.0], 5.0, None)
    """
    import numpy as np

    infos = dict(infos)
    mask = np.asarray(infos.pop("_final_obs"))
    final_obs, final_info = infos.pop("final_obs"), infos.pop("final_info")
    infos.pop("_final_info", None)
    observations = np.full(num_envs, None, dtype=object)
    per_env = np.full(num_envs, None, dtype=object)
    for i in np.flatnonzero(mask):
        observations[i] = final_obs[i]
        per_env[i] = _unbatch(final_info, i)
    infos.update(final_observation=observations, _final_observation=mask, final_info=per_env, _final_info=mask.copy())
    return infos


class StepClock:
    """Counts env steps and times those after the ``start``-th, inside the process.

    Example:
        >>> clock = StepClock(start=2)
        >>> for now in (0.0, 1.0, 1.5, 2.0, 2.5):
        ...     clock.tick(1, now)
        >>> clock.steps, clock.rate()
        (5, 2.0)
    """

    def __init__(self, start: int) -> None:
        self.start, self.steps = start, 0
        self.marked: tuple[int, float] | None = None  # (steps, time) at the first tick past start
        self.last = 0.0

    def tick(self, n: int, now: float | None = None) -> None:
        """``n`` env steps have just ended (``now``: ``time.perf_counter()`` unless given)."""
        now = time.perf_counter() if now is None else now
        self.steps += n
        if self.marked is None and self.steps >= self.start:
            self.marked = (self.steps, now)
        self.last = now

    def rate(self) -> float | None:
        """Env steps per second after the mark; None before two ticks past it."""
        if self.marked is None or self.steps <= self.marked[0]:
            return None
        return (self.steps - self.marked[0]) / (self.last - self.marked[1])


def legacy_vector_api(clock: StepClock | None = None):
    """Make ``gymnasium.vector.SyncVectorEnv`` behave as in gymnasium 0.29 (see the module doc);
    each ``step`` ticks ``clock`` when one is given."""
    import gymnasium as gym

    base = gym.vector.SyncVectorEnv

    class LegacySyncVectorEnv(base):
        """``SyncVectorEnv`` with same-step autoreset and 0.29's ``final_observation`` / ``final_info``."""

        def __init__(self, env_fns, *args, **kwargs):
            kwargs.setdefault("autoreset_mode", gym.vector.AutoresetMode.SAME_STEP)
            super().__init__(env_fns, *args, **kwargs)

        def step(self, actions):
            obs, rewards, terminations, truncations, infos = super().step(actions)
            if "final_obs" in infos:
                infos = legacy_final_infos(infos, self.num_envs)
            if clock is not None:
                clock.tick(self.num_envs)
            return obs, rewards, terminations, truncations, infos

    gym.vector.SyncVectorEnv = LegacySyncVectorEnv
    return LegacySyncVectorEnv


def historical_to_module():
    """Make ``preserve_module_state=False`` the default of ``TensorDictBase.to_module`` where
    tensordict has the argument (see the module doc); returns the original, or None."""
    import functools
    import inspect

    from tensordict import TensorDictBase

    original = TensorDictBase.to_module
    if "preserve_module_state" not in inspect.signature(original).parameters:
        return None

    @functools.wraps(original)
    def to_module(self, module, **kwargs):
        kwargs.setdefault("preserve_module_state", False)
        return original(self, module, **kwargs)

    TensorDictBase.to_module = to_module
    return original


def run(
    script: str | Path, script_args: list[str], *, threads: int, hidden: tuple[int, int], time_from: int | None = None
) -> dict:
    """Run ``script`` as ``__main__`` under the protocol; return what ``PEER_RESULT`` prints."""
    import torch

    torch.set_num_threads(threads)
    import pybullet_envs_gymnasium  # noqa: F401  (registers the Bullet tasks)

    stub_wandb()
    clock = StepClock(time_from) if time_from is not None else None
    legacy_vector_api(clock)
    historical_to_module()
    saved_argv = sys.argv
    sys.argv = [str(script), *script_args]
    try:
        with resized_linear(hidden) as built:
            runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv = saved_argv
    check_resized(built, hidden)
    out = {"layers": built, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if clock is not None and clock.rate() is not None:
        out.update(steps_per_s=clock.rate(), timed_steps=clock.steps - clock.marked[0])
    return out


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    ours, script_args = (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", help="the peer's script")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    p.add_argument("--hidden", type=int, nargs=2, default=[400, 300], help="hidden sizes (default 400 300)")
    p.add_argument(
        "--time-from",
        type=int,
        default=None,
        metavar="N",
        help="also time the env steps after the N-th inside the process (steps_per_s in PEER_RESULT)",
    )
    args = p.parse_args(ours)
    out = run(args.script, script_args, threads=args.threads, hidden=tuple(args.hidden), time_from=args.time_from)
    print("PEER_RESULT " + json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
