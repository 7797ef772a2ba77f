"""DelayedUpdateHook: the TD3 update cadence, counted; state, priorities, faults."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.trainers.trainers import OptimizationStepper

from td3_rl import TargetUpdater, TD3Loss, make_actor, make_critic
from td3_rl.data.replay import make_replay_buffer
from td3_rl.trainers.hook import DelayedUpdateHook, NonFiniteLossError


# --------------------------------------------------------------------------- recording fakes
class FakeLoss:
    """value_loss / actor_loss on two scalar parameters; logs calls and backward passes."""

    def __init__(self, log: list[str]) -> None:
        self.log = log
        self.critic_w = torch.nn.Parameter(torch.ones(()))
        self.actor_w = torch.nn.Parameter(torch.ones(()))
        self.critic_w.register_hook(lambda g: log.append("critic.backward"))
        self.actor_w.register_hook(lambda g: log.append("actor.backward"))
        self.nan_at: int | None = None
        self.calls = 0

    def value_loss(self, td):
        self.calls += 1
        self.log.append("value_loss")
        loss = (self.critic_w * 2.0).sum()
        if self.nan_at is not None and self.calls >= self.nan_at:
            loss = loss * float("nan")
        return loss, {"td_error": torch.ones(2, td.shape[0])}

    def actor_loss(self, td):
        self.log.append("actor_loss")
        return (self.actor_w * 3.0).sum(), {}


class FakeOptimizer:
    def __init__(self, name: str, log: list[str]) -> None:
        self.name, self.log, self.steps = name, log, 0

    def step(self) -> None:
        self.steps += 1
        self.log.append(f"{self.name}.step")

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.log.append(f"{self.name}.zero_grad")

    def state_dict(self) -> dict:
        return {"steps": self.steps}

    def load_state_dict(self, sd: dict) -> None:
        self.steps = sd["steps"]


class FakeUpdater:
    def __init__(self, log: list[str]) -> None:
        self.log, self.steps = log, 0

    def step(self) -> None:
        self.steps += 1
        self.log.append("target")


def _fake_hook(delay: int):
    log: list[str] = []
    loss = FakeLoss(log)
    critic, actor, updater = FakeOptimizer("critic", log), FakeOptimizer("actor", log), FakeUpdater(log)
    hook = DelayedUpdateHook(loss, critic, actor, updater, policy_delay=delay)
    return hook, log, loss, critic, actor, updater


BATCH = TensorDict({"x": torch.zeros(4)}, [4])
CRITIC = ["value_loss", "critic.backward", "critic.step", "critic.zero_grad"]
ACTOR = ["actor_loss", "actor.backward", "actor.step", "actor.zero_grad", "target"]


@pytest.mark.parametrize("delay, actor_steps", [(2, 5), (3, 3)])
def test_cadence_over_ten_steps(delay, actor_steps):
    hook, log, _, critic, actor, updater = _fake_hook(delay)
    for _ in range(10):
        hook.step(BATCH)
    assert (critic.steps, actor.steps, updater.steps) == (10, actor_steps, actor_steps)
    expected = []
    for i in range(1, 11):
        expected += CRITIC + (ACTOR if i % delay == 0 else [])
    assert log == expected  # exact order: critic first, then actor, then targets
    assert (hook.num_updates, hook.num_actor_updates) == (10, actor_steps)


def test_delay_one_updates_everything_every_step():
    hook, log, *_ = _fake_hook(1)
    hook.step(BATCH)
    assert log == CRITIC + ACTOR


def test_trainer_call_signature_and_stepper_type():
    hook, log, *_ = _fake_hook(2)
    assert isinstance(hook, OptimizationStepper)
    out = hook.step(object(), BATCH)  # what torchrl's Trainer passes: (trainer, sub_batch)
    assert set(out.keys()) == {"loss_qvalue", "loss_actor"}
    assert out["loss_actor"].item() == 0.0  # no actor step yet
    out = hook.step(BATCH)
    assert out["loss_actor"].item() == 3.0
    out = hook.step(BATCH)  # critic-only: carries the latest actor loss
    assert out["loss_actor"].item() == 3.0 and not out["loss_qvalue"].requires_grad


def test_state_dict_keeps_the_phase():
    hook, *_ = _fake_hook(2)
    for _ in range(3):
        hook.step(BATCH)
    sd = hook.state_dict()
    resumed, log, _, _, actor, updater = _fake_hook(2)
    resumed.load_state_dict(sd)
    assert actor.steps == 1  # optimizer states come back with the hook
    resumed.step(BATCH)  # step 4: an actor step
    assert log[-1] == "target" and resumed.num_actor_updates == 2
    with pytest.raises(ValueError, match="policy_delay"):
        _fake_hook(3)[0].load_state_dict(sd)
    with pytest.raises(KeyError):
        resumed.load_state_dict({"num_updates": 1})


@pytest.mark.parametrize("delay", [0, -1, 1.5, True, "2"])
def test_invalid_delay(delay):
    log: list[str] = []
    with pytest.raises((ValueError, TypeError)):
        DelayedUpdateHook(
            FakeLoss(log), FakeOptimizer("c", log), FakeOptimizer("a", log), FakeUpdater(log), policy_delay=delay
        )


def test_invalid_components():
    log: list[str] = []
    loss, opt, upd = FakeLoss(log), FakeOptimizer("c", log), FakeUpdater(log)
    with pytest.raises(TypeError, match="value_loss"):
        DelayedUpdateHook(object(), opt, opt, upd)
    with pytest.raises(TypeError, match="critic_optimizer"):
        DelayedUpdateHook(loss, object(), opt, upd)
    with pytest.raises(TypeError, match="target_updater"):
        DelayedUpdateHook(loss, opt, opt, object())
    with pytest.raises(ValueError, match="tau"):
        TargetUpdater(_real_loss(), tau=0.0)  # tau is the updater's to check


def test_nan_loss_raises_before_any_step():
    hook, log, loss, critic, actor, updater = _fake_hook(2)
    hook.step(BATCH)
    loss.nan_at = 2
    with pytest.raises(NonFiniteLossError, match="critic loss is nan at optimisation step 2"):
        hook.step(BATCH)
    assert (critic.steps, actor.steps, updater.steps, hook.num_updates) == (1, 0, 0, 1)


# --------------------------------------------------------------------------- with the real loss
SPEC = Bounded(-2.0, 2.0, shape=(1,))


def _real_loss() -> TD3Loss:
    torch.manual_seed(0)
    return TD3Loss(make_actor(SPEC, 3, hidden_sizes=(16,)), make_critic(SPEC, 3, hidden_sizes=(16,)), action_spec=SPEC)


def _batch(n: int = 16) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, 3),
            "action": torch.rand(n, 1) * 4 - 2,
            "next": {
                "observation": torch.randn(n, 3),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _real_hook(loss: TD3Loss, delay: int = 2, **kw) -> DelayedUpdateHook:
    return DelayedUpdateHook(
        loss,
        torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=1e-2),
        torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=1e-2),
        TargetUpdater(loss, tau=0.1),
        policy_delay=delay,
        **kw,
    )


def test_targets_move_only_on_actor_steps():
    loss = _real_loss()
    hook = _real_hook(loss, delay=2)
    batch = _batch()

    def snap(td):
        return td.detach().clone()

    targets, actor = snap(loss.target_qvalue_network_params), snap(loss.actor_network_params)
    hook.step(batch)  # critic only
    assert (loss.target_qvalue_network_params == targets).all()
    assert (loss.target_actor_network_params == snap(loss.target_actor_network_params)).all()
    assert (loss.actor_network_params == actor).all()
    hook.step(batch)  # actor + targets
    assert not (loss.target_qvalue_network_params == targets).all()
    assert not (loss.actor_network_params == actor).all()
    assert hook.target_updater.num_updates == 1


def test_plain_torchrl_loss_and_soft_update():
    """The hook drives TorchRL's own TD3Loss and SoftUpdate just as well."""
    from torchrl.objectives import SoftUpdate
    from torchrl.objectives import TD3Loss as TorchRLTD3Loss

    loss = TorchRLTD3Loss(
        make_actor(SPEC, 3, hidden_sizes=(16,)), make_critic(SPEC, 3, hidden_sizes=(16,)), action_spec=SPEC
    )
    hook = DelayedUpdateHook(
        loss,
        torch.optim.Adam(list(loss.qvalue_network_params.values(True, True))),
        torch.optim.Adam(list(loss.actor_network_params.values(True, True))),
        SoftUpdate(loss, tau=0.5),
        policy_delay=2,
    )
    batch = _batch()
    target = loss.target_actor_network_params.detach().clone()
    hook.step(batch)
    assert (loss.target_actor_network_params == target).all()
    hook.step(batch)
    assert not (loss.target_actor_network_params == target).all()
    hook.load_state_dict(hook.state_dict())  # SoftUpdate's own state round-trips too


@pytest.mark.needs_per
def test_priorities_follow_td_error():
    loss = _real_loss()
    rb = make_replay_buffer(capacity=64, batch_size=16, prioritized=True, device="cpu")
    rb.extend(_batch(64))
    hook = _real_hook(loss, replay_buffer=rb)
    before = rb.sampler._sum_tree.query(0, 64)
    sample = rb.sample()
    hook.step(sample)
    td_error = sample["td_error"]
    assert td_error.shape == (16,)
    assert rb.sampler._sum_tree.query(0, 64) != pytest.approx(before)


def test_no_priority_update_for_uniform_buffer():
    loss = _real_loss()
    rb = make_replay_buffer(capacity=64, batch_size=16, device="cpu")
    rb.extend(_batch(64))
    sample = rb.sample()
    _real_hook(loss, replay_buffer=rb).step(sample)
    assert "td_error" not in sample.keys()


def test_docs_examples_run():
    """docs/hook.md's examples (torchrl is imported above, so its INFO lines stay out)."""
    import doctest
    from pathlib import Path

    doc = Path(__file__).resolve().parents[2] / "docs" / "hook.md"
    result = doctest.testfile(
        str(doc), module_relative=False, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    )
    assert result.failed == 0
