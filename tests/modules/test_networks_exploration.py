"""Network builders and exploration noise."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from td3_rl import AdditiveGaussianExploration, make_actor, make_critic, make_critic_ensemble
from td3_rl.modules.networks import MLP


def test_actor_respects_asymmetric_bounds_and_default_sizes():
    spec = Bounded(low=torch.tensor([-2.0, 0.0]), high=torch.tensor([1.0, 3.0]))
    actor = make_actor(spec, 5)
    widths = [m.out_features for m in actor.module.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [400, 300, 2]
    obs = TensorDict({"observation": torch.randn(256, 5, generator=torch.Generator().manual_seed(0))}, [256])
    a = actor(obs)["action"]
    assert (a >= spec.space.low).all() and (a <= spec.space.high).all()
    # Saturate tanh both ways: the actions land on the bounds, per dimension.
    out = [m for m in actor.module.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        out.weight.zero_()
        out.bias.copy_(torch.tensor([-50.0, 50.0]))
    torch.testing.assert_close(actor(obs)["action"], torch.tensor([-2.0, 3.0]).expand(256, 2))
    with torch.no_grad():
        out.bias.copy_(torch.tensor([50.0, -50.0]))
    torch.testing.assert_close(actor(obs)["action"], torch.tensor([1.0, 0.0]).expand(256, 2))


def test_builders_accept_specs():
    obs_spec = Composite(observation=Unbounded(shape=(7,)))
    spec = Bounded(-1.0, 1.0, shape=(3,))
    critic = make_critic(spec, obs_spec, hidden_sizes=(8,))
    td = TensorDict({"observation": torch.randn(4, 7), "action": torch.zeros(4, 3)}, [4])
    assert critic(td)["state_action_value"].shape == (4, 1)


def test_ensemble_members_differ_and_match_single_mlps():
    spec = Bounded(-1.0, 1.0, shape=(2,))
    ens = make_critic_ensemble(spec, 3, num_critics=3, hidden_sizes=(8, 8))
    x = torch.randn(6, 5)
    out = ens.module(x)
    assert out.shape == (6, 3)
    w = ens.module.weights
    assert not torch.equal(w[0][0], w[0][1])
    for i in range(3):
        single = MLP(5, 1, (8, 8))
        linears = [m for m in single if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            for layer, (wt, bs) in zip(linears, zip(ens.module.weights, ens.module.biases)):
                layer.weight.copy_(wt[i]), layer.bias.copy_(bs[i])
        torch.testing.assert_close(single(x).squeeze(-1), out[:, i])


def test_non_bounded_action_spec_is_rejected():
    with pytest.raises(ValueError, match="Bounded"):
        make_actor(Unbounded(shape=(2,)), 3)


def test_exploration_noise_scale_clip_and_deterministic_switch():
    low, high = torch.tensor([-4.0, 0.0]), torch.tensor([4.0, 0.5])
    noise = AdditiveGaussianExploration(Bounded(low=low, high=high), sigma=0.1)
    mid = (low + high) / 2
    td = TensorDict({"action": mid.expand(20000, 2).clone()}, [20000])
    torch.manual_seed(0)
    out = noise(td.clone())["action"]
    std = (out - mid).std(0)
    torch.testing.assert_close(std, 0.1 * (high - low) / 2, rtol=0.05, atol=0)
    edge = TensorDict({"action": high.expand(1000, 2).clone()}, [1000])
    assert (noise(edge)["action"] <= high).all()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(noise(td.clone())["action"], td["action"])
    with pytest.raises(ValueError):
        AdditiveGaussianExploration(Bounded(low=low, high=high), sigma=-1)
