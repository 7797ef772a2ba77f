"""The critic ensemble as the critic of td3_rl's TD3Loss and of TorchRL's SACLoss and DDPGLoss.

Each is trained a few hundred Pendulum-v1 steps with TorchRL's ``Collector``, as a
TorchRL user would compose it.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import DDPGLoss, SACLoss, SoftUpdate

from td3_rl import AdditiveGaussianExploration, TargetUpdater, TD3Loss, make_actor, make_critic, make_critic_ensemble
from td3_rl._fast import manual_update
from td3_rl._fast.fused_calls import FusedCalls
from td3_rl.modules.networks import MLP, EnsembleReduce, ensemble_members, reduce_ensemble
from td3_rl.trainers.hook import DelayedUpdateHook

SPEC = Bounded(-2.0, 2.0, shape=(1,))
HIDDEN = (32, 32)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny networks gain nothing from a second thread, and on a busy machine lose a lot."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _batch(n: int = 16) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.randn(n, 3, generator=g),
            "action": torch.rand(n, 1, generator=g) * 4 - 2,
            "next": {
                "observation": torch.randn(n, 3, generator=g),
                "reward": torch.randn(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _flat(params) -> torch.Tensor:
    return torch.cat([t.detach().reshape(-1) for t in params.values(True, True) if t.requires_grad])


def test_one_critic_is_told_from_an_ensemble_by_its_network_type():
    assert ensemble_members(make_critic(SPEC, 3, hidden_sizes=(8,))) is None
    # a plain MLP with N outputs is one critic with N outputs, not an ensemble
    assert ensemble_members(TensorDictModule(MLP(4, 2, (8,)), ["observation", "action"], ["q"])) is None
    twin = make_critic_ensemble(SPEC, 3, num_critics=3, hidden_sizes=(8,))
    members = ensemble_members(twin)
    assert len(members) == 3 and all(m.in_keys == twin.in_keys and m.out_keys == twin.out_keys for m in members)
    td = _batch()
    values = twin(td.clone())["state_action_value"]
    for i, member in enumerate(members):
        torch.testing.assert_close(member(td.clone())["state_action_value"][:, 0], values[:, i])


def test_splitting_an_ensemble_draws_no_random_numbers():
    twin = make_critic_ensemble(SPEC, 3, hidden_sizes=(8,))
    state = torch.random.get_rng_state()
    ensemble_members(twin)
    assert torch.equal(state, torch.random.get_rng_state())


def test_td3loss_takes_the_ensemble_as_its_critics_on_the_fast_path():
    torch.manual_seed(0)
    actor = make_actor(SPEC, 3, hidden_sizes=HIDDEN)
    twin = make_critic_ensemble(SPEC, 3, num_critics=3, hidden_sizes=HIDDEN)
    loss = TD3Loss(actor, twin, action_spec=SPEC, num_qvalue_nets=3)
    as_list = TD3Loss(actor, ensemble_members(twin), action_spec=SPEC, num_qvalue_nets=3)
    assert isinstance(loss.calls, FusedCalls) and manual_update.supports(loss)
    batch = _batch()
    torch.manual_seed(1)
    got_loss, got = loss.value_loss(batch)
    torch.manual_seed(1)
    want_loss, want = as_list.value_loss(batch)
    torch.testing.assert_close(got_loss, want_loss, rtol=0, atol=0)
    # the N predicted values are the ensemble's own N outputs
    torch.testing.assert_close(got["pred_value"], twin(batch.clone())["state_action_value"].T.detach())
    with pytest.raises(ValueError, match="pass num_qvalue_nets=3"):
        TD3Loss(actor, twin, action_spec=SPEC)  # num_qvalue_nets defaults to 2


def _pendulum(policy, total=300, random=100):
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return Collector(env, policy, frames_per_batch=50, total_frames=total, init_random_frames=random)


def _train(collector, update, batch_size=32):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=batch_size)
    updates = 0
    for data in collector:
        rb.extend(data.reshape(-1))
        if len(rb) < 100:
            continue
        for _ in range(data.numel()):
            out = update(rb.sample())
            updates += 1
    collector.shutdown()
    return updates, out


def test_td3loss_with_an_ensemble_trains_on_pendulum():
    torch.manual_seed(0)
    actor = make_actor(SPEC, 3, hidden_sizes=HIDDEN)
    loss = TD3Loss(actor, make_critic_ensemble(SPEC, 3, hidden_sizes=HIDDEN), action_spec=SPEC)
    hook = DelayedUpdateHook(
        loss,
        torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3),
        torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3),
        TargetUpdater(loss, tau=0.005),
    )
    before = loss.qvalue_network_params.clone()
    policy = TensorDictSequential(actor, AdditiveGaussianExploration(SPEC, sigma=0.1))
    updates, out = _train(_pendulum(policy), hook.step)
    assert updates == 250 and torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    moved = loss.qvalue_network_params - before
    first = [t[0] for t in moved.values(True, True)]
    second = [t[1] for t in moved.values(True, True)]
    assert all(a.abs().sum() > 0 for a in first + second)  # both members learn, separately
    assert any(not torch.equal(a, b) for a, b in zip(first, second))


def _sac_actor() -> ProbabilisticActor:
    net = torch.nn.Sequential(MLP(3, 2, HIDDEN), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=SPEC,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": SPEC.space.low, "high": SPEC.space.high},
        return_log_prob=True,
    )


def _one_optimizer_update(loss, updater):
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)

    def update(batch):
        losses = loss(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        updater.step()
        return losses.detach()

    return update


def test_sacloss_takes_the_ensemble_members_and_trains_on_pendulum():
    torch.manual_seed(0)
    twin = make_critic_ensemble(SPEC, 3, hidden_sizes=HIDDEN)
    with pytest.raises(RuntimeError, match="shape"):  # TorchRL's SAC reads one value per critic
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            SACLoss(_sac_actor(), twin, num_qvalue_nets=2)(_batch())
    actor = _sac_actor()
    loss = SACLoss(actor, ensemble_members(twin), num_qvalue_nets=2)
    # the loss's two critics start from the ensemble's two members
    start = [w for w in twin.module.weights]
    torch.testing.assert_close(loss.qvalue_network_params["module", "0", "weight"], start[0].detach())
    updates, out = _train(_pendulum(actor), _one_optimizer_update(loss, SoftUpdate(loss, tau=0.005)))
    assert updates == 250 and all(torch.isfinite(out[k]) for k in ("loss_actor", "loss_qvalue", "loss_alpha"))
    assert not torch.equal(loss.qvalue_network_params["module", "0", "weight"], start[0].detach())


@pytest.mark.parametrize("reduction", ["mean", "min"])
def test_ddpgloss_takes_the_reduced_ensemble_and_trains_on_pendulum(reduction):
    torch.manual_seed(0)
    twin = make_critic_ensemble(SPEC, 3, hidden_sizes=HIDDEN)
    actor = make_actor(SPEC, 3, hidden_sizes=HIDDEN)
    with pytest.raises(RuntimeError, match="shape"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            DDPGLoss(actor, twin)(_batch())
    critic = reduce_ensemble(twin, reduction)
    assert isinstance(critic.module, EnsembleReduce) and critic.module.ensemble is twin.module
    values = twin(_batch())["state_action_value"]
    want = values.mean(-1, keepdim=True) if reduction == "mean" else values.amin(-1, keepdim=True)
    torch.testing.assert_close(critic(_batch())["state_action_value"], want)
    loss = DDPGLoss(actor, critic)
    before = _flat(loss.value_network_params)
    policy = TensorDictSequential(actor, AdditiveGaussianExploration(SPEC, sigma=0.1))
    updates, out = _train(_pendulum(policy), _one_optimizer_update(loss, SoftUpdate(loss, tau=0.005)))
    assert updates == 250 and torch.isfinite(out["loss_value"]) and torch.isfinite(out["loss_actor"])
    assert not torch.equal(_flat(loss.value_network_params), before)
    with pytest.raises(ValueError, match="'mean' or 'min'"):
        reduce_ensemble(twin, "max")


def test_an_ensemble_with_hooks_is_not_split_silently():
    twin = make_critic_ensemble(SPEC, 3, hidden_sizes=(8,))
    twin.module.register_forward_hook(lambda m, i, o: o * 2)
    with pytest.raises(ValueError, match="hooks or parametrizations"):
        TD3Loss(make_actor(SPEC, 3, hidden_sizes=(8,)), twin, action_spec=SPEC)
