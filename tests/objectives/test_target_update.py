"""Soft/hard target updates and the loss-bound updater."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from td3_rl import TargetUpdater, TD3Loss, hard_update_, make_actor, make_critic, soft_update_


def test_soft_update_exact_values_on_lists_modules_and_tensordicts():
    tgt, src = [torch.tensor([0.0, 10.0])], [torch.tensor([1.0, 20.0])]
    soft_update_(tgt, src, tau=0.1)
    torch.testing.assert_close(tgt[0], torch.tensor([0.1, 11.0]))

    a, b = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    with torch.no_grad():
        a.weight.fill_(1.0), a.bias.fill_(1.0), b.weight.fill_(3.0), b.bias.fill_(-1.0)
    soft_update_(a, b, tau=0.25)
    torch.testing.assert_close(a.weight, torch.full((1, 2), 1.5))
    torch.testing.assert_close(a.bias, torch.full((1,), 0.5))
    assert a.weight.grad is None

    td_t = TensorDict({"x": torch.zeros(3), "n": {"y": torch.ones(2)}}, [])
    td_s = TensorDict({"x": torch.ones(3), "n": {"y": torch.zeros(2)}}, [])
    soft_update_(td_t, td_s, tau=1.0)
    assert torch.equal(td_t["x"], torch.ones(3)) and torch.equal(td_t["n", "y"], torch.zeros(2))


def test_hard_update_copies():
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    hard_update_(a, b)
    assert torch.equal(a.weight, b.weight) and torch.equal(a.bias, b.bias)


@pytest.mark.parametrize("tau", [0.0, -0.1, 1.5, float("nan")])
def test_tau_is_validated(tau):
    with pytest.raises(ValueError, match="tau"):
        soft_update_([torch.zeros(1)], [torch.ones(1)], tau=tau)


def test_mismatched_shapes_are_rejected():
    with pytest.raises(ValueError, match="shape"):
        soft_update_([torch.zeros(2)], [torch.ones(3)], tau=0.5)


def _loss():
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    return TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)), action_spec=spec)


def test_updater_moves_targets_only_on_step():
    loss = _loss()
    upd = TargetUpdater(loss, tau=0.5)
    before = {n: getattr(loss, n).clone() for n in ("target_actor_network_params", "target_qvalue_network_params")}
    with torch.no_grad():
        for name in ("actor_network_params", "qvalue_network_params"):
            for t in getattr(loss, name).values(True, True):
                t.add_(1.0)
    for n, old in before.items():
        assert (getattr(loss, n) == old).all(), "targets moved before step()"
    upd.step()
    for n, old in before.items():
        src = getattr(loss, n[len("target_") :])
        expected = old.apply(lambda t, s: 0.5 * t + 0.5 * s, src)
        for got, exp in zip(getattr(loss, n).values(True, True), expected.values(True, True)):
            torch.testing.assert_close(got, exp)
    assert upd.num_updates == 1


def test_updater_state_dict_round_trip_and_validation():
    loss = _loss()
    upd = TargetUpdater(loss, tau=0.01)
    upd.step()
    other = TargetUpdater(loss, tau=0.5)
    other.load_state_dict(upd.state_dict())
    assert other.tau == 0.01 and other.num_updates == 1
    with pytest.raises(ValueError, match="tau"):
        TargetUpdater(loss, tau=0)
    with pytest.raises(ValueError, match="no target"):
        TargetUpdater(torch.nn.Linear(2, 2))


def test_updater_works_on_a_torchrl_loss():
    from torchrl.objectives import DDPGLoss

    spec = Bounded(-1.0, 1.0, shape=(2,))
    loss = DDPGLoss(
        make_actor(spec, 3, hidden_sizes=(8,)),
        make_critic(spec, 3, hidden_sizes=(8,)),
        delay_actor=True,
        delay_value=True,
    )
    upd = TargetUpdater(loss, tau=1.0)
    with torch.no_grad():
        for t in loss.actor_network_params.values(True, True):
            t.add_(1.0)
    upd.step()
    assert (loss.target_actor_network_params == loss.actor_network_params.detach()).all()
