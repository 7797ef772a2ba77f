"""Our TD3 update against Stable-Baselines3's, step for step.

SB3's TD3 is the peer in ``benchmarks/bench_returns.py``. Here both start from the
same weights (SB3's initial networks copied into ours), see the same batches and the
same smoothing noise (the same seed before each update: both draw it first, with the
action's shape), and every parameter, online and target, must agree after each of
``K`` updates. This pins everything a learning-curve comparison cannot separate from
seed noise: the target, the loss reduction over critics, the delay phase, the order
"actor step, then targets", τ, and Adam's settings.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3.common.logger import configure  # noqa: E402
from stable_baselines3.common.type_aliases import ReplayBufferSamples  # noqa: E402

from td3_rl import TD3Loss, TargetUpdater, make_actor, make_critic, make_optimizers  # noqa: E402
from td3_rl.hooks import DelayedUpdateHook  # noqa: E402
from torchrl.data import Bounded  # noqa: E402
from torchrl.objectives import ValueEstimators  # noqa: E402

OBS, ACT, HIDDEN, BATCH, UPDATES = 7, 3, (32, 24), 16, 6


class _Spaces(gym.Env):
    """Only the spaces SB3 needs to build its networks; never stepped."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)


class _FixedBatches:
    """Stands in for SB3's replay buffer: hands out our batches in order."""

    def __init__(self, batches: list[TensorDict]) -> None:
        self.batches, self.i = batches, 0

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        b = self.batches[self.i]
        self.i += 1
        assert batch_size == b.shape[0]
        return ReplayBufferSamples(
            observations=b["observation"], actions=b["action"], next_observations=b["next", "observation"],
            dones=b["next", "terminated"].float(), rewards=b["next", "reward"],
        )


def _batches(n: int) -> list[TensorDict]:
    g = torch.Generator().manual_seed(7)
    out = []
    for _ in range(n):
        terminated = torch.rand(BATCH, 1, generator=g) < 0.2
        truncated = ~terminated & (torch.rand(BATCH, 1, generator=g) < 0.2)
        out.append(TensorDict({
            "observation": torch.randn(BATCH, OBS, generator=g),
            "action": torch.rand(BATCH, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(BATCH, OBS, generator=g),
                "reward": torch.randn(BATCH, 1, generator=g),
                "terminated": terminated, "truncated": truncated, "done": terminated | truncated,
            },
        }, [BATCH]))
    return out


def _copy_linears(src: torch.nn.Sequential, dst: torch.nn.Module) -> None:
    """SB3's and our MLPs are both Linear/ReLU sequences with the Linears at 0, 2, 4."""
    with torch.no_grad():
        for i, layer in enumerate(src):
            if isinstance(layer, torch.nn.Linear):
                dst[i].weight.copy_(layer.weight)
                dst[i].bias.copy_(layer.bias)


def _ours_from(model) -> tuple[TD3Loss, DelayedUpdateHook]:
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    actor = make_actor(spec, OBS, hidden_sizes=HIDDEN)
    critics = [make_critic(spec, OBS, hidden_sizes=HIDDEN) for _ in range(2)]
    _copy_linears(model.actor.mu, actor.module[0])
    for ours, theirs in zip(critics, model.critic.q_networks):
        _copy_linears(theirs, ours.module)
    # The loss copies the online weights into its targets here, as SB3 does at init.
    loss = TD3Loss(actor, critics, action_spec=spec, num_qvalue_nets=2, policy_noise=model.target_policy_noise,
                   noise_clip=model.target_noise_clip, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=model.gamma)
    critic_opt, actor_opt = make_optimizers(loss, lr_critic=1e-3, lr_actor=1e-3)
    hook = DelayedUpdateHook(loss, critic_opt, actor_opt, TargetUpdater(loss, tau=model.tau), policy_delay=2)
    return loss, hook


def _assert_same(loss: TD3Loss, model, step: int) -> None:
    pairs = [
        (loss.actor_network_params, model.actor.mu, "actor"),
        (loss.target_actor_network_params, model.actor_target.mu, "target actor"),
    ]
    for params, mu, name in pairs:
        for i in (0, 2, 4):
            for kind in ("weight", "bias"):
                ours = params["module", "0", str(i), kind]
                torch.testing.assert_close(ours, getattr(mu[i], kind), rtol=1e-5, atol=1e-6,
                                           msg=lambda m: f"{name} layer {i} {kind} after update {step}: {m}")
    for params, nets, name in [(loss.qvalue_network_params, model.critic.q_networks, "critic"),
                               (loss.target_qvalue_network_params, model.critic_target.q_networks, "target critic")]:
        for c, net in enumerate(nets):
            for i in (0, 2, 4):
                for kind in ("weight", "bias"):
                    ours = params["module", str(i), kind][c]
                    torch.testing.assert_close(ours, getattr(net[i], kind), rtol=1e-5, atol=1e-6,
                                               msg=lambda m: f"{name} {c} layer {i} {kind} after update {step}: {m}")


def test_update_matches_stable_baselines3_step_for_step():
    from stable_baselines3 import TD3

    torch.manual_seed(0)
    model = TD3("MlpPolicy", _Spaces(), learning_rate=1e-3, batch_size=BATCH, tau=0.005, gamma=0.99,
                policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
                policy_kwargs={"net_arch": list(HIDDEN), "n_critics": 2}, device="cpu", seed=0)
    model.set_logger(configure(None, []))
    loss, hook = _ours_from(model)
    batches = _batches(UPDATES)
    model.replay_buffer = _FixedBatches(batches)
    _assert_same(loss, model, 0)

    start = loss.actor_network_params.clone()
    for k, batch in enumerate(batches, start=1):
        torch.manual_seed(100 + k)
        model.train(gradient_steps=1, batch_size=BATCH)
        torch.manual_seed(100 + k)
        hook.step(batch.clone())
        _assert_same(loss, model, k)
    assert hook.num_actor_updates == UPDATES // 2 and model._n_updates == UPDATES
    # The comparison covered updates that moved the networks.
    assert (loss.actor_network_params["module", "0", "0", "weight"] - start["module", "0", "0", "weight"]).abs().max() > 1e-4
