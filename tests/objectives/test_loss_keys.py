"""Every key of TD3Loss remapped, flat and nested, as a TorchRL user remaps them.

The remapped loss must read each entry from its new place (it equals the default loss
on the same numbers), on the fused backend as on the reference one, in the
hand-written update too, and in a real TorchRL ``Collector`` loop.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.utils import unravel_key
from torchrl.data import Bounded, Composite, LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
from torchrl.objectives import TD3Loss as TorchRLTD3Loss
from torchrl.objectives import ValueEstimators

from td3_rl import TargetUpdater, TD3Loss, make_actor, make_critic
from td3_rl._fast import manual_update
from td3_rl._fast.fused_calls import FusedCalls
from td3_rl.objectives.network_calls import TensorDictCalls
from td3_rl.trainers.hook import DelayedUpdateHook

OBS, ACT, B, HIDDEN = 3, 2, 16, (32, 32)
SPEC = Bounded(torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0]), shape=(ACT,))

DEFAULT = {
    "observation": "observation",
    "action": "action",
    "reward": "reward",
    "done": "done",
    "terminated": "terminated",
    "state_action_value": "state_action_value",
    "priority": "td_error",
    "priority_weight": "priority_weight",
}
FLAT = {
    "observation": "obs",
    "action": "act",
    "reward": "r",
    "done": "finished",
    "terminated": "term",
    "state_action_value": "q",
    "priority": "prio",
    "priority_weight": "w",
}
NESTED = {name: ("agent", key) for name, key in FLAT.items()}
CASES = {"flat": FLAT, "nested": NESTED}


def _loss(keys: dict, fast_path: bool = True, **kw) -> TD3Loss:
    torch.manual_seed(0)
    actor = make_actor(SPEC, OBS, hidden_sizes=HIDDEN, observation_key=keys["observation"], action_key=keys["action"])
    critic = make_critic(
        SPEC,
        OBS,
        hidden_sizes=HIDDEN,
        observation_key=keys["observation"],
        action_key=keys["action"],
        value_key=keys["state_action_value"],
    )
    loss = TD3Loss(actor, critic, action_spec=SPEC, fast_path=fast_path, **kw)
    loss.set_keys(**{k: v for k, v in keys.items() if k != "observation"})
    return loss


def _batch(keys: dict, seed: int = 1, weights: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    term = torch.rand(B, 1, generator=g) < 0.3
    entries = {
        keys["observation"]: torch.randn(B, OBS, generator=g),
        keys["action"]: SPEC.low + (SPEC.high - SPEC.low) * torch.rand(B, ACT, generator=g),
        ("next", keys["observation"]): torch.randn(B, OBS, generator=g),
        ("next", keys["reward"]): torch.randn(B, 1, generator=g),
        ("next", keys["terminated"]): term,
        ("next", keys["done"]): term | (torch.rand(B, 1, generator=g) < 0.2),
    }
    if weights:
        entries[keys["priority_weight"]] = torch.rand(B, generator=g) + 0.5
    td = TensorDict({}, [B])
    for key, value in entries.items():
        td.set(unravel_key(key), value)
    return td


def _numbers(loss: TD3Loss, batch: TensorDict) -> list[torch.Tensor]:
    torch.manual_seed(7)
    q_loss, meta = loss.value_loss(batch)
    pi_loss, meta_pi = loss.actor_loss(batch)
    return [q_loss, pi_loss, meta["td_error"], meta["target_value"], meta_pi["state_action_value_actor"]]


@pytest.mark.parametrize("action_key", ["act", ("agent", "action")])
def test_an_actor_writing_another_action_key_is_accepted_like_torchrl_and_named_with_set_keys(action_key):
    actor = make_actor(SPEC, OBS, hidden_sizes=(8,), action_key=action_key)
    critic = make_critic(SPEC, OBS, hidden_sizes=(8,), action_key=action_key)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        TorchRLTD3Loss(actor, critic, action_spec=SPEC)  # TorchRL accepts it at construction too
    loss = TD3Loss(actor, critic, action_spec=SPEC)
    keys = {**DEFAULT, "action": action_key}
    batch = _batch(keys)
    # Like TorchRL, the loss does not guess the key from the actor; it says what to call.
    with pytest.raises(KeyError, match=r"set_keys\(action="):
        loss.value_loss(batch)
    loss.set_keys(action=action_key)
    assert isinstance(loss.calls, FusedCalls)
    got = _numbers(loss, batch)
    assert all(torch.isfinite(t).all() for t in got)


@pytest.mark.parametrize("case", CASES)
def test_remapped_keys_read_every_entry_from_its_new_place(case):
    """Same weights, same numbers under other names: the losses are the default loss's."""
    keys = CASES[case]
    want = _numbers(_loss(DEFAULT), _batch(DEFAULT))
    got = _numbers(_loss(keys), _batch(keys))
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("weights", [False, True])
def test_fused_backend_equals_the_reference_with_remapped_keys(case, weights):
    keys = CASES[case]
    fast, ref = _loss(keys), _loss(keys, fast_path=False)
    assert isinstance(fast.calls, FusedCalls) and isinstance(ref.calls, TensorDictCalls)
    batch = _batch(keys, weights=weights)
    for a, b in zip(_numbers(fast, batch), _numbers(ref, batch)):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("case", CASES)
def test_hand_written_update_with_remapped_keys_gives_autograds_gradients(case):
    keys = CASES[case]
    manual, auto = _loss(keys), _loss(keys)
    assert manual_update.supports(manual)
    batch = _batch(keys)
    for which in ("value", "actor"):
        torch.manual_seed(3)
        got, _ = getattr(manual_update, f"{which}_loss_with_grads")(manual, batch)
        torch.manual_seed(3)
        want, _ = getattr(auto, f"{which}_loss")(batch)
        want.backward()
        torch.testing.assert_close(got, want.detach(), rtol=1e-6, atol=1e-6)
    for name in ("qvalue_network_params", "actor_network_params"):
        for g, w in zip(getattr(manual, name).values(True, True), getattr(auto, name).values(True, True)):
            if w.requires_grad:
                torch.testing.assert_close(g.grad, w.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("case", CASES)
def test_forward_writes_the_priority_under_the_remapped_key(case):
    keys = CASES[case]
    batch = _batch(keys)
    _loss(keys)(batch)
    assert batch.get(unravel_key(keys["priority"])).shape == (B,)
    assert "td_error" not in batch.keys(True)


def test_in_keys_name_every_remapped_entry_once_and_flat():
    loss = _loss(NESTED)
    assert loss.in_keys == [
        ("agent", "act"),
        ("next", "agent", "r"),
        ("next", "agent", "finished"),
        ("next", "agent", "term"),
        ("agent", "obs"),
        ("next", "agent", "obs"),
    ]
    assert set(loss.in_keys) <= set(_batch(NESTED).keys(True, True))


@pytest.mark.parametrize("case", CASES)
def test_value_estimator_reads_and_writes_the_remapped_keys(case):
    """TD(1) goes through TorchRL's estimator (no inline TD(0)), with the loss's keys."""
    keys = CASES[case]
    got_loss, want_loss = _loss(keys), _loss(DEFAULT)
    for loss in (got_loss, want_loss):
        loss.make_value_estimator(ValueEstimators.TD1, gamma=0.9)
    got, want = _batch(keys).reshape(2, B // 2), _batch(DEFAULT).reshape(2, B // 2)
    for a, b in zip(_numbers(got_loss, got), _numbers(want_loss, want)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_critic_that_reads_another_action_key_is_refused_with_the_fix():
    actor = make_actor(SPEC, OBS, hidden_sizes=(8,), action_key="act")
    critic = make_critic(SPEC, OBS, hidden_sizes=(8,))  # reads "action"
    loss = TD3Loss(actor, critic, action_spec=SPEC)
    loss.set_keys(action="act")
    with pytest.raises(KeyError, match=r"the critic reads .* among its in_keys"):
        loss.value_loss(_batch({**DEFAULT, "action": "act"}))


def test_bounds_from_a_composite_spec_under_another_action_key():
    composite = Composite(act=SPEC, other=Bounded(-9.0, 9.0, shape=(1,)))
    actor = make_actor(SPEC, OBS, hidden_sizes=(8,), action_key="act")
    critic = make_critic(SPEC, OBS, hidden_sizes=(8,), action_key="act")
    loss = TD3Loss(actor, critic, action_spec=composite)  # found at the actor's key before set_keys
    torch.testing.assert_close(loss.min_action, SPEC.low)
    torch.testing.assert_close(loss.max_action, SPEC.high)
    # set_keys re-reads the bounds from the composite
    loss.set_keys(action="other")
    torch.testing.assert_close(loss.max_action, torch.tensor([9.0]))
    # nested, in a multi-agent container (shape [n_agents]): the first agent's row
    agents = Composite(agent=Composite(action=SPEC.expand(4, ACT), shape=(4,)))
    actor = make_actor(SPEC, OBS, hidden_sizes=(8,), action_key=("agent", "action"))
    critic = make_critic(SPEC, OBS, hidden_sizes=(8,), action_key=("agent", "action"))
    torch.testing.assert_close(TD3Loss(actor, critic, action_spec=agents).action_scale, (SPEC.high - SPEC.low) / 2)
    with pytest.raises(ValueError, match="holds no 'action' entry"):
        TD3Loss(make_actor(SPEC, OBS, hidden_sizes=(8,)), critic, action_spec=Composite(act=SPEC))


@pytest.fixture
def one_thread():
    """Tiny networks gain nothing from a second thread, and on a busy machine lose a lot."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _renamed_pendulum(nested: bool):
    from torchrl.envs import GymEnv, RenameTransform, TransformedEnv

    obs, rew, act = (("agent", "obs"), ("agent", "r"), ("agent", "act")) if nested else ("obs", "r", "act")
    env = TransformedEnv(
        GymEnv("Pendulum-v1"),
        RenameTransform(
            in_keys=["observation", "reward", "done", "terminated"],
            out_keys=[obs, rew, "finished", "term"],
            in_keys_inv=["action"],
            out_keys_inv=[act],
            create_copy=False,
        ),
    )
    env.set_seed(0)
    keys = {**FLAT, "observation": obs, "reward": rew, "action": act, "priority_weight": "priority_weight"}
    return env, keys


@pytest.mark.needs_per
@pytest.mark.parametrize("nested", [False, True])
def test_trains_on_pendulum_with_torchrls_collector_and_remapped_keys(nested, one_thread):
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector

    from td3_rl import AdditiveGaussianExploration

    torch.manual_seed(0)
    env, keys = _renamed_pendulum(nested)
    spec = env.full_action_spec[keys["action"]]
    actor = make_actor(spec, 3, hidden_sizes=HIDDEN, observation_key=keys["observation"], action_key=keys["action"])
    critic = make_critic(
        spec, 3, hidden_sizes=HIDDEN, observation_key=keys["observation"], action_key=keys["action"], value_key="q"
    )
    loss = TD3Loss(actor, critic, action_spec=env.full_action_spec)  # bounds found at the actor's key
    loss.set_keys(**{k: v for k, v in keys.items() if k != "observation"})
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1000),
        sampler=PrioritizedSampler(1000, alpha=0.6, beta=0.4),
        batch_size=32,
        priority_key="prio",
    )
    hook = DelayedUpdateHook(
        loss,
        torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3),
        torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3),
        TargetUpdater(loss, tau=0.005),
        replay_buffer=rb,
    )
    explore = TensorDictSequential(actor, AdditiveGaussianExploration(spec, sigma=0.1, action_key=keys["action"]))
    collector = Collector(env, explore, frames_per_batch=50, total_frames=300, init_random_frames=100)
    before = loss.actor_network_params.clone()
    for data in collector:
        rb.extend(data.reshape(-1))
        if len(rb) >= 100:
            for _ in range(data.numel()):
                out = hook.step(rb.sample())
    collector.shutdown()
    assert isinstance(loss.calls, FusedCalls) and manual_update.supports(loss)  # the fast route ran
    assert hook.num_updates == 250 and torch.isfinite(out["loss_qvalue"])
    assert not (loss.actor_network_params == before).all()
    weights = rb.sample(return_info=True)[1]["priority_weight"]
    assert weights.std() > 0  # priorities moved under the remapped key
