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
from torchrl.data import Bounded  # noqa: E402
from torchrl.objectives import ValueEstimators  # noqa: E402

from td3_rl import TargetUpdater, TD3Loss, make_actor, make_critic, make_optimizers  # noqa: E402
from td3_rl.trainers.hook import DelayedUpdateHook  # noqa: E402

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
            observations=b["observation"],
            actions=b["action"],
            next_observations=b["next", "observation"],
            dones=b["next", "terminated"].float(),
            rewards=b["next", "reward"],
        )


def _batches(n: int) -> list[TensorDict]:
    g = torch.Generator().manual_seed(7)
    out = []
    for _ in range(n):
        terminated = torch.rand(BATCH, 1, generator=g) < 0.2
        truncated = ~terminated & (torch.rand(BATCH, 1, generator=g) < 0.2)
        out.append(
            TensorDict(
                {
                    "observation": torch.randn(BATCH, OBS, generator=g),
                    "action": torch.rand(BATCH, ACT, generator=g) * 2 - 1,
                    "next": {
                        "observation": torch.randn(BATCH, OBS, generator=g),
                        "reward": torch.randn(BATCH, 1, generator=g),
                        "terminated": terminated,
                        "truncated": truncated,
                        "done": terminated | truncated,
                    },
                },
                [BATCH],
            )
        )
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
    loss = TD3Loss(
        actor,
        critics,
        action_spec=spec,
        num_qvalue_nets=2,
        policy_noise=model.target_policy_noise,
        noise_clip=model.target_noise_clip,
        loss_function="l2",
    )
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
                torch.testing.assert_close(
                    ours,
                    getattr(mu[i], kind),
                    rtol=1e-5,
                    atol=1e-6,
                    msg=lambda m: f"{name} layer {i} {kind} after update {step}: {m}",
                )
    for params, nets, name in [
        (loss.qvalue_network_params, model.critic.q_networks, "critic"),
        (loss.target_qvalue_network_params, model.critic_target.q_networks, "target critic"),
    ]:
        for c, net in enumerate(nets):
            for i in (0, 2, 4):
                for kind in ("weight", "bias"):
                    ours = params["module", str(i), kind][c]
                    torch.testing.assert_close(
                        ours,
                        getattr(net[i], kind),
                        rtol=1e-5,
                        atol=1e-6,
                        msg=lambda m: f"{name} {c} layer {i} {kind} after update {step}: {m}",
                    )


def test_update_matches_stable_baselines3_step_for_step():
    from stable_baselines3 import TD3

    torch.manual_seed(0)
    model = TD3(
        "MlpPolicy",
        _Spaces(),
        learning_rate=1e-3,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        policy_kwargs={"net_arch": list(HIDDEN), "n_critics": 2},
        device="cpu",
        seed=0,
    )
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
    assert (
        loss.actor_network_params["module", "0", "0", "weight"] - start["module", "0", "0", "weight"]
    ).abs().max() > 1e-4


def test_collected_transitions_match_stable_baselines3():
    """The data side: the same env seed and actions give SB3's replay rows, flags included.

    Hopper under random actions falls within tens of steps (termination) and a 12-step
    time limit cuts the episodes that do not (truncation), so both end kinds and the
    auto-resets between episodes are covered. SB3 stores the true last observation of
    an episode from ``infos["terminal_observation"]``; ours must store it too.
    """
    from stable_baselines3 import TD3

    from td3_rl._fast.collector import TransitionCollector
    from td3_rl.envs.tasks import make_env, register_pybullet, resolve_env_id

    steps, limit, seed = 400, 12, 3
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3)).astype(np.float32)

    env = make_env("hopper", seed=seed, max_episode_steps=limit)
    actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(8,))
    collector = TransitionCollector(
        env,
        actor,
        frames_per_batch=steps,
        total_frames=steps,
        init_random_frames=steps,
        exploration_noise=0.1,
        seed=seed,
    )
    queue = iter(actions)
    collector._random_action = lambda: next(queue)  # the warm-up draw, replaced by our sequence
    ours = collector.collect(steps)
    collector.shutdown()

    register_pybullet()
    sb3_env = gym.make(resolve_env_id("hopper"), max_episode_steps=limit)
    # PyBullet's first reset loads the robot and leaves the potential behind the first
    # step's reward term; make_env's seeding already reset our env once, so reset SB3's once.
    sb3_env.reset(seed=seed)
    model = TD3(
        "MlpPolicy",
        sb3_env,
        learning_starts=steps + 1,
        buffer_size=steps,
        action_noise=None,
        policy_kwargs={"net_arch": [8]},
        device="cpu",
        seed=seed,
    )
    queue_sb3 = iter(actions)
    model.action_space.sample = lambda: next(queue_sb3)
    model.learn(total_timesteps=steps)
    rb = model.replay_buffer
    sb3_env.close()

    terminated = rb.dones[:steps, 0] * (1 - rb.timeouts[:steps, 0])
    n_term, n_trunc = int(terminated.sum()), int(rb.timeouts[:steps, 0].sum())
    assert n_term >= 3 and n_trunc >= 3, (n_term, n_trunc)  # both kinds of episode end were covered
    # SB3 steps the env with its [-1, 1] action mapped back to the bounds; that round
    # trip moves an action by an ulp, and the simulation follows to ~1e-5.
    np.testing.assert_allclose(ours["action"].numpy(), rb.actions[:steps, 0], rtol=0, atol=1e-6)
    close = {"rtol": 0, "atol": 1e-4}
    np.testing.assert_allclose(ours["observation"].numpy(), rb.observations[:steps, 0], **close)
    np.testing.assert_allclose(ours["next", "observation"].numpy(), rb.next_observations[:steps, 0], **close)
    np.testing.assert_allclose(ours["next", "reward"].numpy()[:, 0], rb.rewards[:steps, 0], **close)
    np.testing.assert_array_equal(ours["next", "terminated"].numpy()[:, 0], terminated.astype(bool))
    # SB3 records a time-out only where the episode did not also terminate; either way
    # such a step is not bootstrapped, and so it is not by our loss (terminated is set).
    ours_timeout = ours["next", "truncated"] & ~ours["next", "terminated"]
    np.testing.assert_array_equal(ours_timeout.numpy()[:, 0], rb.timeouts[:steps, 0].astype(bool))
