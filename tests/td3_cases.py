"""Shared test cases of the TD3 loss: batches, losses built from fixed seeds, and an
independent plain-PyTorch computation of the paper's formulas (the oracle)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from td3_rl import TD3Loss, make_actor, make_critic

OBS, HIDDEN, B = 5, (16, 12), 32

BOUNDS = {
    "unit": (torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0])),
    "asymmetric": (torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0])),
}


def make_batch(low, high, seed=1, terminated_frac=0.3, batch=B):
    g = torch.Generator().manual_seed(seed)
    act_dim = low.numel()
    action = low + (high - low) * torch.rand(batch, act_dim, generator=g)
    term = torch.rand(batch, 1, generator=g) < terminated_frac
    trunc = (torch.rand(batch, 1, generator=g) < 0.3) & ~term
    return TensorDict(
        {
            "observation": torch.randn(batch, OBS, generator=g),
            "action": action,
            "next": {
                "observation": torch.randn(batch, OBS, generator=g),
                "reward": torch.randn(batch, 1, generator=g),
                "terminated": term,
                "truncated": trunc,
                "done": term | trunc,
            },
        },
        batch_size=[batch],
    )


def build(low, high, n=2, seed=0, **kw):
    torch.manual_seed(seed)
    spec = Bounded(low=low, high=high)
    actor = make_actor(spec, OBS, hidden_sizes=HIDDEN)
    critic = make_critic(spec, OBS, hidden_sizes=HIDDEN)
    loss = TD3Loss(actor, critic, action_spec=spec, num_qvalue_nets=n, **kw)
    # Make targets differ from the online nets so the test can tell them apart.
    with torch.no_grad():
        for name in ("target_actor_network_params", "target_qvalue_network_params"):
            for key, t in getattr(loss, name).items(True, True):
                if key[-1] in ("weight", "bias"):  # not the action-scaling buffers
                    t.add_(0.05 * torch.randn_like(t))
    return loss


# ---------------------------------------------------------------- reference
def linears(params, prefix):
    """[(W, b), ...] of an MLP, read by explicit key from a parameter TensorDict."""
    out, i = [], 0
    while ("module", *prefix, str(i), "weight") in params.keys(True, True):
        out.append((params.get(("module", *prefix, str(i), "weight")), params.get(("module", *prefix, str(i), "bias"))))
        i += 2
    return out


def ref_mlp(x, layers):
    for j, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if j < len(layers) - 1:
            x = torch.relu(x)
    return x


def ref_actor(obs, layers, low, high):
    return (high + low) / 2 + (high - low) / 2 * torch.tanh(ref_mlp(obs, layers))


def ref_critic(obs, act, layers):
    return ref_mlp(torch.cat([obs, act], -1), layers).squeeze(-1)


def leaf_copy(params, n=None):
    """Independent leaf copies (grad-enabled) of a parameter TensorDict's tensors."""
    return params.apply(lambda t: t.detach().clone().requires_grad_(t.requires_grad))


def trainable(params):
    return [t for t in params.values(True, True) if t.requires_grad]


def reference(loss, batch, eps, low, high, gamma=0.99, sigma=0.2, c=0.5):
    n = loss.num_qvalue_nets
    actor_p = leaf_copy(loss.actor_network_params)
    critic_p = leaf_copy(loss.qvalue_network_params)
    t_actor = linears(loss.target_actor_network_params.detach(), ("0",))
    t_critic = [linears(loss.target_qvalue_network_params.detach()[i], ()) for i in range(n)]
    critics = [linears(critic_p[i], ()) for i in range(n)]
    actor = linears(actor_p, ("0",))
    scale = (high - low) / 2
    s, a = batch["observation"], batch["action"]
    s2, r = batch["next", "observation"], batch["next", "reward"].squeeze(-1)
    term = batch["next", "terminated"].squeeze(-1).float()
    # target action with clipped, range-scaled smoothing noise
    a2 = ref_actor(s2, t_actor, low, high) + torch.clamp(sigma * eps, -c, c) * scale
    a2 = torch.max(torch.min(a2, high), low)
    q2 = torch.stack([ref_critic(s2, a2, t_critic[i]) for i in range(n)]).min(0).values
    y = (r + gamma * (1 - term) * q2).detach()
    qs = [ref_critic(s, a, critics[i]) for i in range(n)]
    critic_loss = sum(((q - y) ** 2).mean() for q in qs)
    critic_grads = torch.autograd.grad(critic_loss, trainable(critic_p))
    pi = ref_actor(s, actor, low, high)
    actor_loss = -ref_critic(s, pi, [(w.detach(), b.detach()) for w, b in critics[0]]).mean()
    actor_grads = torch.autograd.grad(actor_loss, trainable(actor_p))
    return y, critic_loss, critic_grads, actor_loss, actor_grads


def checked_value_loss(loss, batch, low, high, value_loss):
    """``value_loss(batch)`` checked against the reference with the same smoothing noise.

    Returns ``(loss_q, (y, ref_q, ref_critic_grads, ref_actor_loss, ref_actor_grads))``.
    """
    torch.manual_seed(123)
    loss_q, meta = value_loss(batch)
    torch.manual_seed(123)
    eps = torch.randn(batch.shape[0], low.numel())
    ref = reference(loss, batch, eps, low, high)
    torch.testing.assert_close(meta["target_value"], ref[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(loss_q, ref[1], atol=1e-5, rtol=1e-5)
    assert meta["td_error"].shape == (loss.num_qvalue_nets, batch.shape[0])
    return loss_q, ref
