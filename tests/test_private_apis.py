"""Guards for the private torch / torchrl / tensordict APIs that td3_rl touches.

docs/design.md ("Private APIs we touch") lists each with where it is used and why.
Every guard checks that its API still exists and behaves as the code that uses it
assumes (a type, a signature, a tiny call); when one changes, for example after a
torch or torchrl upgrade, its test fails with a message that names the API and the
files that use it. The last tests scan ``td3_rl/`` and ``benchmarks/`` for underscore
names of other code and fail on any that no guard covers.
"""

from __future__ import annotations

import argparse
import ast
import copy
import inspect
import re
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictParams
from torch import nn
from torchrl.data import Bounded

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Guard:
    api: str
    used_in: tuple[str, ...]
    check: Callable[..., None]
    names: tuple[str, ...]  # how the source scan below sees the API
    needs_run: bool  # the check takes the tiny training run of ``pendulum_run``


GUARDS: dict[str, Guard] = {}


def guard(api: str, *used_in: str, names: tuple[str, ...] = (), needs_run: bool = False):
    """Register ``check`` as the guard of ``api`` (used by the files ``used_in``)."""

    def register(check: Callable[..., None]) -> Callable[..., None]:
        assert api not in GUARDS, f"two guards for {api}"
        GUARDS[api] = Guard(api, used_in, check, names, needs_run)
        return check

    return register


def _expect(ok: bool, what: str) -> None:
    if not ok:
        raise AssertionError(what)


def _spec() -> Bounded:
    return Bounded(-1.0, 1.0, shape=(1,))


def _td3_loss(**kwargs):
    from td3_rl import TD3Loss, make_actor, make_critic

    spec = _spec()
    return TD3Loss(
        make_actor(spec, 3, hidden_sizes=(4,)), make_critic(spec, 3, hidden_sizes=(4,)), action_spec=spec, **kwargs
    )


def _buffer(n: int = 20, capacity: int = 50, **kwargs):
    from td3_rl.data.replay import make_replay_buffer

    rb = make_replay_buffer(capacity=capacity, batch_size=8, **kwargs)
    if n:
        rb.extend(TensorDict({"x": torch.arange(float(n)), "next": {"y": torch.ones(n, 2)}}, [n]))
    return rb


def _per_available() -> None:
    from td3_rl.data.replay import prioritized_available

    if not prioritized_available():
        pytest.skip("torchrl's compiled segment trees do not load with this torch (README: Which torch)")


# ====================================================================== torch
@guard("torch._fused_adam_", "td3_rl/_fast/optim.py", names=("_fused_adam_",))
def _fused_adam():
    torch.manual_seed(0)
    w = torch.randn(5)
    ref = torch.nn.Parameter(w.clone())
    opt = torch.optim.Adam([ref], lr=0.1, betas=(0.8, 0.9), eps=1e-6, weight_decay=0.01, fused=True)
    for _ in range(2):  # the second step starts from the state the first created
        ref.grad = torch.full_like(ref, 0.5)
        opt.step()
    state = opt.state[ref]
    mine = w.clone()
    exp_avg, exp_avg_sq, step = torch.zeros(5), torch.zeros(5), torch.tensor(0.0)
    for _ in range(2):
        step.add_(1)
        torch._fused_adam_(
            [mine],
            [torch.full_like(mine, 0.5)],
            [exp_avg],
            [exp_avg_sq],
            [],
            [step],
            lr=0.1,
            beta1=0.8,
            beta2=0.9,
            weight_decay=0.01,
            eps=1e-6,
            amsgrad=False,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
    _expect(torch.equal(mine, ref.detach()), "its update differs from torch.optim.Adam(fused=True)")
    _expect(torch.equal(exp_avg, state["exp_avg"]) and torch.equal(exp_avg_sq, state["exp_avg_sq"]), "moments differ")


@guard("Adam.state.step/exp_avg/exp_avg_sq", "td3_rl/_fast/optim.py")
def _adam_state_layout():
    # LeanAdam reads the state the stock step creates, and the group options its short path excludes.
    p = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.Adam([p], lr=0.1, fused=True)
    p.grad = torch.ones(3)
    opt.step()
    state = opt.state[p]
    _expect({"step", "exp_avg", "exp_avg_sq"} <= set(state), f"state keys are {sorted(state)}")
    _expect(isinstance(state["step"], torch.Tensor) and state["step"].dim() == 0, "step is not a 0-dim tensor")
    keys = {"fused", "amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay", "betas"}
    keys |= {"lr", "weight_decay", "eps"}
    _expect(keys <= set(opt.param_groups[0]), f"param group lacks {sorted(keys - set(opt.param_groups[0]))}")


@guard("torch.optim.Adam.step.__wrapped__", "td3_rl/_fast/optim.py", names=("__wrapped__",))
def _adam_step_wrapped():
    from td3_rl._fast.optim import LeanAdam

    torch.optim.Adam([torch.nn.Parameter(torch.ones(1))])  # Optimizer wraps Adam.step on first use
    _expect(callable(getattr(torch.optim.Adam.step, "__wrapped__", None)), "Adam.step has no __wrapped__")
    # LeanAdam's fallback calls it: the step hooks must run once per step, on every path.
    p = torch.nn.Parameter(torch.ones(3))
    opt, calls = LeanAdam([p], lr=0.1), []
    opt.register_step_pre_hook(lambda *a: calls.append("pre"))
    opt.register_step_post_hook(lambda *a: calls.append("post"))
    for _ in range(3):  # the first step is the stock one (it creates the state), then the short path
        p.grad = torch.ones(3)
        opt.step()
    _expect(calls == ["pre", "post"] * 3, f"step hooks ran {calls}")


@guard("Optimizer._patch_step_function", "td3_rl/_fast/optim.py")
def _optimizer_patches_subclass_step():
    from td3_rl._fast.optim import LeanAdam

    LeanAdam([torch.nn.Parameter(torch.ones(1))])
    _expect(getattr(LeanAdam.step, "hooked", False), "Optimizer no longer wraps a subclass's step with its hooks")


@guard(
    "torch._C._are_functorch_transforms_active",
    "td3_rl/_fast/batched_linear.py",
    names=("_C", "_are_functorch_transforms_active"),
)
def _functorch_active():
    fn = torch._C._are_functorch_transforms_active
    _expect(fn() is False, "True outside any transform")
    inside = []
    torch.vmap(lambda x: inside.append(fn()) or x)(torch.ones(2, 1))
    _expect(inside == [True], f"under torch.vmap it returned {inside}")


@guard("torch._foreach_lerp_", "td3_rl/objectives/target_update.py", names=("_foreach_lerp_",))
def _foreach_lerp():
    a, b = [torch.zeros(3), torch.ones(2)], [torch.ones(3), torch.full((2,), 3.0)]
    torch._foreach_lerp_(a, b, 0.25)
    _expect(torch.equal(a[0], torch.full((3,), 0.25)) and torch.equal(a[1], torch.full((2,), 1.5)), f"got {a}")


@guard("torch._foreach_copy_", "td3_rl/objectives/target_update.py", names=("_foreach_copy_",))
def _foreach_copy():
    a, b = [torch.zeros(3), torch.zeros(2)], [torch.ones(3), torch.full((2,), 3.0)]
    torch._foreach_copy_(a, b)
    _expect(all(torch.equal(x, y) for x, y in zip(a, b)), f"got {a}")


def _activation_backward(op: str, into: bool) -> None:
    out = torch.tensor([[-1.0, 0.0, 0.5], [2.0, -3.0, 0.25]]).relu() if op == "threshold" else torch.rand(2, 3).tanh()
    g = torch.randn(2, 3)
    want = g * (out > 0) if op == "threshold" else g * (1 - out * out)
    overload = getattr(torch.ops.aten, f"{op}_backward")
    args = (g.clone(), out, 0) if op == "threshold" else (g.clone(), out)
    if into:
        buf = args[0]
        res = overload.grad_input(*args, grad_input=buf)
        _expect(res.data_ptr() == buf.data_ptr(), "grad_input= did not write into the given tensor")
    else:
        res = overload(*args)
    torch.testing.assert_close(res, want)


for _op in ("threshold", "tanh"):
    for _into in (False, True):
        _name = f"torch.ops.aten.{_op}_backward" + (".grad_input" if _into else "")
        guard(_name, "td3_rl/_fast/manual_grad.py", names=(_name,))(
            lambda op=_op, into=_into: _activation_backward(op, into)
        )


@guard(
    "torch.ops.mkldnn._linear_pointwise",
    "benchmarks/bench_cpu.py",
    names=("torch.ops.mkldnn._linear_pointwise",),
)
def _onednn_linear():
    x, w, b = torch.randn(4, 3), torch.randn(5, 3), torch.randn(5)
    out = torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")
    torch.testing.assert_close(out, torch.addmm(b, x, w.t()))


@guard("gymnasium vector info '_final_obs'", "benchmarks/peer_runner.py", names=("_final_obs",))
def _gym_final_obs():
    import gymnasium as gym

    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.TimeLimit(gym.make("Pendulum-v1"), 2)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    try:
        envs.reset(seed=0)
        envs.step(np.zeros((1, 1), np.float32))
        *_, infos = envs.step(np.zeros((1, 1), np.float32))
        _expect("_final_obs" in infos and bool(infos["_final_obs"][0]), f"info keys are {sorted(infos)}")
        _expect(infos["final_obs"][0].shape == (3,), "final_obs does not hold the last observation")
    finally:
        envs.close()


_GLOBAL_HOOKS = {
    "_global_forward_hooks": ("register_module_forward_hook", lambda m, i, o: None),
    "_global_forward_pre_hooks": ("register_module_forward_pre_hook", lambda m, i: None),
    "_global_backward_hooks": ("register_module_full_backward_hook", lambda m, gi, go: None),
    "_global_backward_pre_hooks": ("register_module_full_backward_pre_hook", lambda m, go: None),
}


def _global_hook_dict(name: str) -> None:
    from torch.nn.modules import module as globals_

    register, hook = _GLOBAL_HOOKS[name]
    table = getattr(globals_, name)
    _expect(isinstance(table, dict) and not table, f"{name} is {type(table).__name__} {table!r}, not an empty dict")
    handle = getattr(globals_, register)(hook)
    try:
        _expect(len(getattr(globals_, name)) == 1, f"{register} did not add to {name}")
    finally:
        handle.remove()


for _name in _GLOBAL_HOOKS:
    guard(f"torch.nn.modules.module.{_name}", "td3_rl/_fast/fused_calls.py", names=(_name,))(
        lambda name=_name: _global_hook_dict(name)
    )

_MODULE_HOOKS = {
    "_forward_hooks": [
        ("register_forward_hook", (lambda m, i, o: None,), {}),
        ("register_forward_hook", (lambda m, a, k, o: None,), {"with_kwargs": True}),
    ],
    "_forward_pre_hooks": [
        ("register_forward_pre_hook", (lambda m, i: None,), {}),
        ("register_forward_pre_hook", (lambda m, a, k: None,), {"with_kwargs": True}),
    ],
    "_backward_hooks": [
        ("register_full_backward_hook", (lambda m, gi, go: None,), {}),
        ("register_backward_hook", (lambda m, gi, go: None,), {}),
    ],
    "_backward_pre_hooks": [("register_full_backward_pre_hook", (lambda m, go: None,), {})],
}


def _module_hook_dict(name: str) -> None:
    for register, args, kwargs in _MODULE_HOOKS[name]:
        m = nn.Linear(2, 2)
        table = getattr(m, name)  # _HookWatch keeps the dicts it read at construction
        _expect(isinstance(table, dict) and not table, f"a fresh module's {name} is {table!r}")
        getattr(m, register)(*args, **kwargs)
        _expect(getattr(m, name) is table and len(table) == 1, f"{register}{kwargs or ''} did not add to {name}")


for _name in _MODULE_HOOKS:
    guard(f"nn.Module.{_name}", "td3_rl/_fast/fused_calls.py", names=(_name,))(
        lambda name=_name: _module_hook_dict(name)
    )


@guard("nn.Module.register_*_hook", "td3_rl/_fast/fused_calls.py")
def _hook_kinds():
    # The watched dicts cover every hook that runs when a module is called; a new kind needs a look.
    from torch.nn.modules import module as globals_

    per_module = {n for n in dir(nn.Module) if n.startswith("register") and "hook" in n}
    expected = {f"register_{k}" for k in ("forward_hook", "forward_pre_hook", "full_backward_hook")}
    expected |= {"register_full_backward_pre_hook", "register_backward_hook"}
    expected |= {f"register_{k}_{w}_hook" for k in ("state_dict", "load_state_dict") for w in ("pre", "post")}
    _expect(per_module == expected, f"nn.Module's hook kinds changed: {sorted(per_module ^ expected)}")
    module_wide = {n for n in dir(globals_) if n.startswith("register_module_")}
    expected = {f"register_module_{k}_hook" for k in ("forward", "forward_pre", "full_backward", "full_backward_pre")}
    expected |= {"register_module_backward_hook"}
    expected |= {f"register_module_{k}_registration_hook" for k in ("buffer", "module", "parameter")}
    _expect(module_wide == expected, f"the global hook kinds changed: {sorted(module_wide ^ expected)}")


@guard("nn.Module._modules", "td3_rl/_fast/fused_calls.py", names=("_modules",))
def _modules_parametrizations():
    from torch.nn.utils import parametrize

    m = nn.Linear(2, 2)
    children = m._modules
    _expect(isinstance(children, dict) and "parametrizations" not in children, f"_modules is {children!r}")
    parametrize.register_parametrization(m, "weight", nn.Identity())
    _expect(m._modules is children and "parametrizations" in children, "a parametrization is no longer in _modules")


@guard("torch.nn.parameter.is_lazy", "td3_rl/_fast/fused_mlp.py", names=("is_lazy",))
def _is_lazy():
    _expect(nn.parameter.is_lazy(nn.parameter.UninitializedParameter()), "False for an uninitialized parameter")
    _expect(not nn.parameter.is_lazy(nn.Linear(2, 2).weight), "True for an initialized weight")


# ================================================================= tensordict
def _params_and_keys():
    from td3_rl._fast.fused_mlp import MLPProgram

    module = TensorDictModule(nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 1)), ["x"], ["y"])
    return TensorDictParams(TensorDict.from_module(module)), MLPProgram.from_module(module).keys()


@guard("TensorDictParams._param_td", "td3_rl/_fast/fused_mlp.py", names=("_param_td",))
def _param_td():
    from td3_rl._fast.fused_mlp import _direct_leaves

    params, keys = _params_and_keys()
    _expect(type(params._param_td) is TensorDict, f"_param_td is a {type(params._param_td).__name__}")
    leaves = _direct_leaves(params, keys)
    _expect(leaves is not None, "the direct read gave up on a plain TensorDictParams")
    _expect(all(a is params.get(k) for a, k in zip(leaves, keys)), "_param_td holds other tensors than get() returns")


@guard("TensorDictParams._get_post_hook", "td3_rl/_fast/fused_mlp.py", names=("_get_post_hook",))
def _get_post_hook():
    from td3_rl._fast.fused_mlp import _direct_leaves

    params, keys = _params_and_keys()
    _expect(params._get_post_hook == [], f"_get_post_hook is {params._get_post_hook!r}, not an empty list")
    params.register_get_post_hook(lambda td, value: value)
    _expect(len(params._get_post_hook) == 1, "register_get_post_hook did not add to _get_post_hook")
    _expect(_direct_leaves(params, keys) is None, "the direct read ignores a get post-hook")


@guard("TensorDict._tensordict", "td3_rl/_fast/fused_mlp.py", names=("_tensordict",))
def _tensordict_dict():
    td = TensorDict({"a": torch.zeros(2), "n": {"b": torch.ones(2)}}, [2])
    entries = td._tensordict
    _expect(isinstance(entries, dict), f"_tensordict is a {type(entries).__name__}")
    _expect(entries.get("a") is td.get("a"), "_tensordict['a'] is not td.get('a')")
    _expect(type(entries.get("n")) is TensorDict and entries["n"]._tensordict.get("b") is td.get(("n", "b")), "nesting")


@guard("TensorDict.state_dict()._metadata", "td3_rl/trainers/checkpoint.py", names=("_metadata",))
def _state_dict_metadata():
    from td3_rl.trainers.checkpoint import _map_tensors

    td = TensorDict({"a": torch.zeros(5, 2), "n": {"b": torch.ones(5)}}, [5])
    sd = td.state_dict()
    meta = getattr(sd, "_metadata", None)
    _expect(meta is not None and meta[""]["batch_size"] == torch.Size([5]), f"_metadata is {meta!r}")
    copied = _map_tensors(sd, lambda t: t.clone())
    _expect(copied._metadata == meta and copied._metadata is not meta, "_map_tensors did not carry _metadata")
    target = TensorDict({"a": torch.zeros(5, 2), "n": {"b": torch.zeros(5)}}, [5])
    target.load_state_dict(copied)
    _expect(torch.equal(target["n", "b"], torch.ones(5)), "the copied state dict does not load")


# ==================================================== torchrl: replay buffers
_RB = ("td3_rl/_fast/replay_reader.py",)


@guard("ReplayBuffer._storage/_sampler/_writer", *_RB, names=("_storage", "_sampler", "_writer"))
def _rb_parts():
    rb = _buffer()
    _expect(rb._storage is rb.storage and rb._sampler is rb.sampler and rb._writer is rb.writer, "not the public parts")


@guard("ReplayBuffer._batch_size", *_RB, "td3_rl/trainers/resume.py", names=("_batch_size",))
def _rb_batch_size():
    rb = _buffer()
    _expect(rb._batch_size == 8 and rb.batch_size == 8, "_batch_size is not the batch size given")
    rb._batch_size = 4  # a resumed run with another batch_size sets it
    _expect(rb.batch_size == 4 and rb.sample().batch_size == torch.Size([4]), "setting _batch_size does not resize")


@guard("ReplayBuffer._transform", *_RB, names=("_transform",))
def _rb_transform():
    from torchrl.envs import Compose, RewardScaling

    rb = _buffer()
    _expect(isinstance(rb._transform, Compose) and len(rb._transform) == 0, f"_transform is {rb._transform!r}")
    rb.append_transform(RewardScaling(0.0, 1.0, in_keys=["x"]))
    _expect(len(rb._transform) == 1, "append_transform did not add to _transform")


@guard("ReplayBuffer._prefetch", *_RB, names=("_prefetch",))
def _rb_prefetch():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    _expect(_buffer()._prefetch is False, "_prefetch is set without prefetch")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2, prefetch=2)
    _expect(rb._prefetch is True, "prefetch=2 leaves _prefetch False")


@guard(
    "ReplayBuffer._pin_memory/_service_shutdown/_sample_unit/_delayed_init",
    *_RB,
    names=("_pin_memory", "_service_shutdown", "_sample_unit", "_delayed_init"),
)
def _rb_flags():
    # Read with getattr defaults: a rename would silently read the default.
    rb = _buffer()
    for name, value in (("_pin_memory", False), ("_service_shutdown", False), ("_sample_unit", None)):
        _expect(name in vars(rb) and getattr(rb, name) == value, f"{name} is missing or not {value!r}")
    _expect(isinstance(rb._delayed_init, bool) and rb.initialized, "_delayed_init / initialized changed")


@guard("Writer.tracks_generations", *_RB, names=("tracks_generations",))
def _writer_generations():
    _expect(_buffer()._writer.tracks_generations is False, "RoundRobinWriter.tracks_generations is not False")


@guard("TensorStorage._storage", *_RB, "benchmarks/bench_train.py", names=("_storage",))
def _storage_tensordict():
    rb = _buffer(n=20, capacity=50)
    store = rb.storage._storage
    _expect(type(store) is TensorDict and store.batch_size == torch.Size([50]), f"_storage is {type(store).__name__}")
    _expect(torch.equal(store["x"][:20], torch.arange(20.0)), "_storage does not hold the rows written, in order")
    _expect(rb.storage.initialized and rb.storage.ndim == 1 and len(rb.storage) == 20, "initialized/ndim/len changed")
    _expect(store.bytes() > 0, "TensorDict.bytes() changed")


@guard("TensorStorage._rng", *_RB, names=("_rng",))
def _random_sampler_draw():
    rb = _buffer(n=20, capacity=50)
    _expect(rb.storage._rng is None, "a fresh storage has its own generator")
    for generator in (None, torch.Generator().manual_seed(5)):
        if generator is not None:
            rb.set_rng(generator)
            _expect(rb.storage._rng is generator, "set_rng does not reach the storage's _rng")
        state = torch.get_rng_state() if generator is None else generator.get_state()
        stock = rb.sample()["index"]
        if generator is None:
            torch.set_rng_state(state)
        else:
            generator.set_state(state)
        mine = torch.randint(0, len(rb.storage), (8,), generator=rb.storage._rng, device=rb.storage.device)
        _expect(torch.equal(stock, mine), "RandomSampler no longer draws torch.randint(0, len, (n,), generator=_rng)")


@guard(
    "ReplayBuffer.state_dict._storage/_sampler/_len",
    "td3_rl/trainers/checkpoint.py",
    names=("_len",),
)
def _buffer_state_keys():
    from td3_rl.trainers.checkpoint import buffer_state, load_buffer_state

    rb = _buffer(n=20, capacity=50)
    sd = rb.state_dict()
    _expect({"_storage", "_sampler"} <= set(sd), f"state keys are {sorted(sd)}")
    _expect(sd["_storage"]["_len"] == 20 and isinstance(sd["_storage"]["_storage"], dict), "storage state changed")
    saved = buffer_state(rb)
    _expect(saved["_storage"]["_storage"]["x"].shape[0] == 20, "the unwritten rows were saved")
    fresh = _buffer(n=0, capacity=50)
    load_buffer_state(fresh, saved)
    _expect(len(fresh) == 20 and torch.equal(fresh.storage._storage["x"][:20], torch.arange(20.0)), "round trip")
    _expect(fresh.storage._storage.batch_size == torch.Size([50]), "the capacity was not restored")


@guard(
    "PrioritizedSampler._sum_tree/_min_tree/_max_capacity",
    "td3_rl/trainers/checkpoint.py",
    names=("_sum_tree", "_min_tree", "_max_capacity"),
)
def _segment_trees():
    _per_available()
    from td3_rl.trainers.checkpoint import buffer_state, load_buffer_state

    rb = _buffer(n=10, capacity=16, prioritized=True)
    sampler = rb.sampler
    _expect(sampler._max_capacity == 16, f"_max_capacity is {sampler._max_capacity}")
    sd = rb.state_dict()["_sampler"]
    _expect({"_sum_tree", "_min_tree"} <= set(sd), f"sampler state keys are {sorted(sd)}")
    index = torch.arange(16)
    tree = copy.deepcopy(sampler._sum_tree)
    tree[index] = torch.arange(16.0)
    _expect(np.allclose(np.asarray(tree[index]), np.arange(16.0)), "a tree's leaves do not read back by index")
    fresh = _buffer(n=0, capacity=16, prioritized=True)
    load_buffer_state(fresh, buffer_state(rb))
    _expect(np.allclose(np.asarray(fresh.sampler._sum_tree[index]), np.asarray(sampler._sum_tree[index])), "trees")


@guard("PrioritizedSampler._rng", "td3_rl/data/replay.py", names=("_rng",))
def _prioritized_rng():
    _per_available()
    from td3_rl.data.replay import TorchSeededPrioritizedSampler

    s = TorchSeededPrioritizedSampler(16, alpha=0.6, beta=0.4)
    _expect(s._explicit_rng is None and s._rng is torch.default_generator, "the property override is bypassed")
    rb = _buffer(n=10, capacity=16, prioritized=True)
    draws = []
    for numpy_seed in (0, 123):  # torch's seed alone must fix the draw
        np.random.seed(numpy_seed)
        torch.manual_seed(7)
        draws.append(rb.sample()["index"])
    _expect(torch.equal(*draws), "PrioritizedSampler no longer draws from self._rng")


@guard("PrioritizedSampler._beta", "td3_rl/trainers/resume.py", names=("_beta",))
def _prioritized_beta():
    _per_available()
    sampler = _buffer(n=10, capacity=16, prioritized=True, beta=0.4).sampler
    _expect(sampler._beta == 0.4, f"_beta is {getattr(sampler, '_beta', None)!r}")
    sampler._beta = 0.7
    _expect(sampler.beta == 0.7, "beta does not read _beta")


@guard("torchrl._torchrl", "td3_rl/data/replay.py", names=("torchrl._torchrl",))
def _torchrl_extension():
    import importlib.util

    _expect(importlib.util.find_spec("torchrl._torchrl") is not None, "torchrl ships no torchrl._torchrl module")
    try:
        import torchrl._torchrl as ext
    except ImportError as err:  # built against another torch: prioritized replay is off, by design
        pytest.skip(f"torchrl's compiled extension does not load here: {err}")
    missing = [n for n in ("MinSegmentTreeFp32", "SumSegmentTreeFp32") if not hasattr(ext, n)]
    _expect(not missing, f"torchrl._torchrl has no {missing}")


# ============================================================ torchrl: losses
_LOSS = ("td3_rl/objectives/td3.py",)


@guard("LossModule._set_deprecated_ctor_keys", *_LOSS, names=("_set_deprecated_ctor_keys",))
def _deprecated_ctor_keys():
    loss = _td3_loss()
    loss._set_deprecated_ctor_keys(priority=None)
    with pytest.raises(RuntimeError, match="deprecated"):
        loss._set_deprecated_ctor_keys(priority="p")


@guard("LossModule._reduce_loss", *_LOSS, names=("_reduce_loss",))
def _reduce_loss():
    from torchrl.objectives.common import LossModule

    params = list(inspect.signature(LossModule._reduce_loss).parameters)
    _expect(params[:3] == ["self", "loss", "tensordict"] and "weights" in params, f"signature is {params}")
    loss, x, td = _td3_loss(), torch.tensor([1.0, 2.0, 6.0]), TensorDict({}, [3])
    _expect(loss._reduce_loss(x, tensordict=td).item() == 3.0, "no mask, no weights: not the plain mean")
    _expect(loss._reduce_loss(x, tensordict=td, reduction="sum").item() == 9.0, "not the plain sum")


@guard("LossModule._loss_mask_keys", *_LOSS, names=("_loss_mask_keys",))
def _loss_mask_keys():
    # plain_reduction_scale takes the batch for unmasked when none of these keys is in it.
    loss, x = _td3_loss(), torch.tensor([1.0, 2.0, 6.0])
    keys = loss._loss_mask_keys()
    _expect(isinstance(keys, tuple) and keys, f"_loss_mask_keys() is {keys!r}")
    for key in keys:
        td = TensorDict({}, [3])
        td.set(key, torch.tensor([True, True, False]))
        _expect(loss._reduce_loss(x, tensordict=td).item() == 1.5, f"a mask under {key} is not applied")


@guard("LossModule._maybe_get_priority_weight", *_LOSS, names=("_maybe_get_priority_weight",))
def _priority_weight():
    w = torch.tensor([0.5, 1.0])
    td = TensorDict({"priority_weight": w}, [2])
    _expect(_td3_loss()._maybe_get_priority_weight(td) is w, "the batch's priority_weight is not returned")
    _expect(_td3_loss(use_prioritized_weights=False)._maybe_get_priority_weight(td) is None, "weights not switched off")
    _expect(_td3_loss()._maybe_get_priority_weight(TensorDict({}, [2])) is None, "weights out of nowhere")


@guard("LossModule._prepare_value_estimator_kwargs", *_LOSS, names=("_prepare_value_estimator_kwargs",))
def _prepare_value_estimator():
    from torchrl.objectives.utils import ValueEstimators

    loss = _td3_loss()
    value_type, hp = loss._prepare_value_estimator_kwargs(ValueEstimators.TD0, gamma=0.9)
    _expect(value_type is ValueEstimators.TD0 and hp["gamma"] == 0.9, f"got {value_type}, {hp}")
    value_type, hp = loss._prepare_value_estimator_kwargs(None)
    _expect(value_type is loss.default_value_estimator and "gamma" in hp, f"default: got {value_type}, {hp}")


@guard(
    "LossModule._value_estimator/_forward_value_estimator_keys",
    *_LOSS,
    "td3_rl/trainers/resume.py",
    names=("_value_estimator", "_forward_value_estimator_keys"),
)
def _value_estimator():
    from torchrl.objectives.utils import ValueEstimators
    from torchrl.objectives.value import TD0Estimator

    loss = _td3_loss()
    _expect(loss._value_estimator is None, "an estimator before make_value_estimator")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    _expect(type(loss._value_estimator) is TD0Estimator and loss.value_estimator is loss._value_estimator, "estimator")
    _expect(loss.value_estimator.gamma == 0.9 and not loss.value_estimator.average_rewards, "TD0Estimator's fields")
    gamma = loss._value_estimator.gamma  # a resumed run with another gamma fills it in place
    _expect(isinstance(gamma, torch.Tensor), f"gamma is a {type(gamma).__name__}, not a tensor buffer")
    with torch.no_grad():
        gamma.fill_(0.5)
    _expect(loss.value_estimator.gamma.item() == 0.5, "filling gamma in place does not change the estimator")
    loss.set_keys(reward="r")  # LossModule.set_keys calls our _forward_value_estimator_keys
    _expect(loss.value_estimator.tensor_keys.reward == "r", "set_keys no longer forwards keys to the estimator")


@guard("LossModule._AcceptedKeys", *_LOSS, names=("_AcceptedKeys",))
def _accepted_keys():
    loss = _td3_loss()
    loss.set_keys(priority="p")
    _expect(loss.tensor_keys.priority == "p", "set_keys did not set an _AcceptedKeys field")
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(not_a_key="x")
    loss.set_keys(priority=None)
    _expect(loss.tensor_keys.priority == "td_error", "set_keys(key=None) does not restore the default")


@guard("LossModule._has_update_associated", "td3_rl/objectives/target_update.py", names=("_has_update_associated",))
def _has_update_associated():
    from torchrl.objectives import TD3Loss as TorchRLTD3Loss

    from td3_rl import TargetUpdater, make_actor, make_critic

    spec = _spec()
    theirs = TorchRLTD3Loss(
        make_actor(spec, 3, hidden_sizes=(4,)), make_critic(spec, 3, hidden_sizes=(4,)), action_spec=spec
    )
    for loss in (_td3_loss(), theirs):
        table = loss._has_update_associated
        _expect(table == {"actor_network": False, "qvalue_network": False}, f"{type(loss).__module__}: {table!r}")
        TargetUpdater(loss, tau=0.5)
        _expect(all(table.values()), "TargetUpdater did not mark the targets as updated")


@guard("torchrl.modules.MLP.forward", "td3_rl/_fast/fused_mlp.py", names=("squeeze_output",))
def _torchrl_mlp_forward():
    from torchrl.modules import MLP

    from td3_rl._fast.fused_mlp import MLPProgram

    net = MLP(in_features=5, out_features=2, num_cells=[4])
    x, a = torch.randn(3, 3), torch.randn(3, 2)
    want = nn.Sequential.forward(net, torch.cat([x, a], -1))
    torch.testing.assert_close(net(x, a), want)
    module = TensorDictModule(net, ["x", "a"], ["y"])
    program = MLPProgram.from_module(module)
    _expect(program is not None, "a plain torchrl MLP is no longer read into a program")
    got = program.run(torch.cat([x, a], -1), program.tensors(TensorDict.from_module(module)))
    torch.testing.assert_close(got, want)
    _expect(MLPProgram.from_module(TensorDictModule(MLP(5, (2, 1), num_cells=[4]), ["x"], ["y"])) is None, "reshape")


# =========================================================== torchrl: trainer
@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    """A tiny run through torchrl's Trainer and Collector, with the progress bar."""
    from td3_rl.trainers.config import TD3Config
    from td3_rl.trainers.training import build_trainer

    threads = torch.get_num_threads()
    cfg = TD3Config(
        task="Pendulum-v1",
        total_steps=150,
        init_random_steps=100,
        frames_per_batch=50,
        hidden_sizes=(8,),
        batch_size=16,
        buffer_size=1000,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=0,
        collector="torchrl",
        progress=True,
        threads=1,
        run_dir=str(tmp_path_factory.mktemp("run") / "run"),
    )
    try:
        with pytest.MonkeyPatch.context() as patch:  # a bar is drawn only on a terminal: pretend stderr is one
            patch.setattr("td3_rl.trainers.assembly.is_terminal", lambda stream: True)
            trainer = build_trainer(cfg)
        built = {"stop": trainer._stop_training, "carriers": []}
        # Read where a checkpoint reads it (td3_rl._fast.collector.collector_carrier): in a post_steps hook, while the collector runs.
        trainer.register_op(
            "post_steps", lambda: built["carriers"].append(getattr(trainer.collector, "_carrier", None))
        )
        trainer.train()
        trainer.td3.eval_env.close()
    finally:
        torch.set_num_threads(threads)
    return trainer, built


@guard(
    "Trainer._optim_count",
    "td3_rl/trainers/resume.py",
    "td3_rl/trainers/checkpoint.py",
    names=("_optim_count",),
    needs_run=True,
)
def _optim_count(trainer, built):
    _expect(trainer._optim_count == trainer.td3.hook.num_updates > 0, f"_optim_count is {trainer._optim_count}")


@guard("Trainer._stop_training", "td3_rl/trainers/schedule.py", names=("_stop_training",), needs_run=True)
def _stop_training(trainer, built):
    _expect(built["stop"] is False, "a fresh Trainer's _stop_training is not False")
    trainer.request_stop()
    _expect(trainer._stop_training is True, "request_stop() does not set _stop_training")


@guard("Trainer._pbar", "td3_rl/trainers/schedule.py", names=("_pbar",), needs_run=True)
def _pbar(trainer, built):
    from tqdm import tqdm

    bar = getattr(trainer, "_pbar", None)
    _expect(isinstance(bar, tqdm), f"_pbar is {bar!r}")
    _expect(bar.unit == "step", "the bar did not exist yet when the setup hook ran")


@guard("Collector._carrier", "td3_rl/_fast/collector.py", names=("_carrier",), needs_run=True)
def _carrier(trainer, built):
    from td3_rl.envs.state import env_state

    carriers = built["carriers"]
    _expect(len(carriers) == 3, f"post_steps ran {len(carriers)} times for 3 batches")
    carrier = carriers[-1]
    _expect(isinstance(carrier, TensorDict) and "observation" in carrier.keys(), f"_carrier is {carrier!r}")
    state = env_state(trainer.td3.env, carrier)
    _expect(state["exact"] and state["carrier"] is not None, "the pending step is not saved with the env state")


_OP_LISTS = {
    "batch_process": "_batch_process_ops",
    "pre_epoch": "_pre_epoch_ops",
    "process_optim_batch": "_process_optim_batch_ops",
    "post_loss": "_post_loss_ops",
    "process_loss": "_process_loss_ops",
    "optimizer": "_optimizer_ops",
    "post_optim": "_post_optim_ops",
    "post_steps": "_post_steps_ops",
}


@guard(
    "Trainer._*_ops",
    "td3_rl/trainers/stepper_contract.py",
    names=tuple(_OP_LISTS.values()),
    needs_run=True,
)
def _trainer_op_lists(trainer, built):
    class Op:
        def __call__(self, *args, **kwargs):
            return args[0] if args else None

    for dest, name in _OP_LISTS.items():
        ops = getattr(trainer, name)
        before = len(ops)
        op = Op()
        with warnings.catch_warnings():  # torchrl announces the replacement of some stages
            warnings.simplefilter("ignore", FutureWarning)
            trainer.register_op(dest, op.__call__)
        _expect(
            getattr(trainer, name) is ops and len(ops) == before + 1, f"register_op({dest!r}) does not add to {name}"
        )
        entry = ops[-1]
        _expect(isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[1], dict), f"{name} holds {entry!r}")
        owner = getattr(inspect.unwrap(entry[0]), "__self__", None)
        _expect(owner is op, f"{name}: inspect.unwrap no longer reaches the registered op through the timing wrapper")


@guard("Trainer._modules", "td3_rl/trainers/stepper_contract.py", names=("_modules",), needs_run=True)
def _trainer_modules(trainer, built):
    _expect(isinstance(trainer._modules, dict), f"_modules is a {type(trainer._modules).__name__}")
    marker = object()
    trainer.register_module("private_api_probe", marker)
    _expect(trainer._modules.get("private_api_probe") is marker, "register_module does not add to _modules")


@guard("GymWrapper._env", "td3_rl/envs/unwrap.py", names=("_env",))
def _gym_env():
    import gymnasium as gym

    from td3_rl.envs.tasks import make_env
    from td3_rl.envs.unwrap import raw_gym_env

    env = make_env("Pendulum-v1", seed=0)
    try:
        inner = env.base_env._env
        _expect(isinstance(inner, gym.Env) and raw_gym_env(env) is inner, f"_env is {type(inner).__name__}")
        inner.reset(seed=0)
        obs, *_ = inner.step(np.zeros(1, np.float32))
        _expect(obs.shape == (3,), "the wrapped env does not step as a gymnasium env")
    finally:
        env.close()


# ======================================================== outside the three
@guard("GOMP_parallel", "td3_rl/_fast/denormal.py", names=("GOMP_parallel",))
def _gomp_parallel():
    from td3_rl._fast.denormal import _gnu_openmp, set_flush_denormal

    if not sys.platform.startswith("linux"):
        pytest.skip("GNU OpenMP is torch's runtime on Linux only")
    _expect(_gnu_openmp() is not None, "no libgomp with GOMP_parallel among this process's mappings")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        reached = set_flush_denormal(True)
        _expect(reached in (0, 2), f"set_flush_denormal reached {reached} of 2 threads")
    finally:
        set_flush_denormal(False)
        torch.set_num_threads(threads)


@guard("mkl_serv_intel_cpu_true", "td3_rl/_fast/mkl_kernels.py", names=("mkl_serv_intel_cpu_true",))
def _mkl_vendor_check():
    import ctypes
    import platform

    if not sys.platform.startswith("linux") or platform.machine() != "x86_64":
        pytest.skip("torch's wheels carry MKL on Linux x86-64 only here")
    libtorch = Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"
    check = ctypes.CDLL(str(libtorch)).mkl_serv_intel_cpu_true  # AttributeError: no longer exported
    check.restype = ctypes.c_int
    intel = "GenuineIntel" in Path("/proc/cpuinfo").read_text(errors="replace")
    _expect(
        check() == int(intel), f"MKL's vendor check answers {check()} on a{'n Intel' if intel else ' non-Intel'} CPU"
    )


@guard("argparse.ArgumentParser._actions", "td3_rl/cli/sweep_command.py", names=("_actions",))
def _argparse_actions():
    p = argparse.ArgumentParser()
    action = p.add_argument("--x", help="h")
    _expect(action in p._actions and action.dest == "x", "_actions does not list the added arguments")


@guard("ExportedProgram.module() without example_inputs", "td3_rl/trainers/export.py", names=("example_inputs",))
def _exported_module_without_example_inputs_checks_shapes_in_a_pre_hook():
    import io

    batch = torch.export.Dim("batch", min=1)
    program = torch.export.export(torch.nn.Linear(3, 2), (torch.zeros(2, 3),), dynamic_shapes=({0: batch},))
    program.example_inputs = None
    f = io.BytesIO()
    torch.export.save(program, f)
    f.seek(0)
    module = torch.export.load(f).module()
    _expect(not hasattr(module, "_guards_fn"), "a program without example inputs still gets a generated guard")
    try:
        module(torch.zeros(3))
    except RuntimeError as err:
        _expect(str(err).startswith("Unexpected number of dimensions"), f"an unbatched input now reads: {err}")
    else:
        raise AssertionError("an unbatched input is no longer refused")


# ==================================================================== tests
@pytest.mark.parametrize("api", list(GUARDS))
def test_private_api(api, request):
    g = GUARDS[api]
    args = request.getfixturevalue("pendulum_run") if g.needs_run else ()
    try:
        g.check(*args)
    except pytest.skip.Exception:
        raise
    except Exception as err:  # noqa: BLE001 - any failure means the API changed
        pytest.fail(f"private API {g.api} (used by {', '.join(g.used_in)}) changed: {type(err).__name__}: {err}")


# ------------------------------------------------- what no guard covers yet
_LIBRARIES = ("torch", "torchrl", "tensordict")
_IDENT = re.compile(r"_[A-Za-z][A-Za-z0-9_]*")
# Underscore names the scan finds that are not another library's.
_NOT_LIBRARY = {
    "_params": "a suffix: objectives/target_update.py finds target_<name>_params by name",
}


def _sources(root: str) -> list[Path]:
    return sorted((ROOT / root).rglob("*.py"))


def _own_names() -> set[str]:
    """Names td3_rl and the benchmarks define: functions, classes, ``self.`` attributes, globals."""
    own: set[str] = set()
    for path in _sources("td3_rl") + _sources("benchmarks"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                own.add(node.name)
            elif isinstance(node, ast.arg):
                own.add(node.arg)
            elif isinstance(node, ast.keyword) and node.arg:
                own.add(node.arg)
            elif isinstance(node, ast.alias):
                own.add(node.asname or node.name.split(".")[0])
            elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
                for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    for t in ast.walk(target):
                        if isinstance(t, ast.Name):
                            own.add(t.id)
                        elif isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self":
                            own.add(t.attr)
    return own


def _private_uses(path: Path) -> list[tuple[int, str]]:
    """``(line, name)`` of each underscore attribute, identifier-like string, private library
    import and ``torch.ops`` overload in one file."""
    tree = ast.parse(path.read_text())
    in_fstring = {id(c) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for c in ast.walk(n)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            chain = ast.unparse(node)
            if chain.startswith("torch.ops."):
                found.append((node.lineno, chain))
            elif _IDENT.fullmatch(node.attr):
                found.append((node.lineno, node.attr))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in in_fstring:
            if _IDENT.fullmatch(node.value) or node.value == "__wrapped__":
                found.append((node.lineno, node.value))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in _LIBRARIES:
            if any(part.startswith("_") for part in node.module.split(".")):
                found.append((node.lineno, node.module))
            found += [(node.lineno, a.name) for a in node.names if _IDENT.fullmatch(a.name)]
    return found


@pytest.mark.parametrize("root", ["td3_rl", "benchmarks"])
def test_every_private_name_of_another_library_has_a_guard(root):
    own = _own_names()
    guarded = {name for g in GUARDS.values() for name in g.names}
    unguarded = []
    for path in _sources(root):
        for line, name in _private_uses(path):
            if name.startswith("torch.ops."):
                covered = any(g == name or g.startswith(name + ".") for g in guarded)
            else:
                covered = name in own or name in guarded or name in _NOT_LIBRARY
            if not covered:
                unguarded.append(f"{path.relative_to(ROOT)}:{line}: {name}")
    assert not unguarded, (
        "private names of torch / torchrl / tensordict (or another library) without a guard in "
        "tests/test_private_apis.py and a row in docs/design.md's 'Private APIs we touch':\n" + "\n".join(unguarded)
    )


def test_every_guard_names_files_that_exist_and_use_it():
    for g in GUARDS.values():
        for file in g.used_in:
            assert (ROOT / file).is_file(), f"{g.api}: {file} does not exist"
        sources = "".join((ROOT / f).read_text() for f in g.used_in)
        for name in g.names:
            assert name in sources, f"{g.api}: {name} is not used in {', '.join(g.used_in)} any more"


def test_docs_list_every_guard():
    text = (ROOT / "docs" / "design.md").read_text()
    section = text.split("## Private APIs we touch", 1)
    assert len(section) == 2, "docs/design.md has no 'Private APIs we touch' section"
    missing = [api for api in GUARDS if f"`test_private_api[{api}]`" not in section[1]]
    assert not missing, f"docs/design.md's table has no row for {missing}"
