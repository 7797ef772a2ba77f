"""Additive Gaussian exploration noise scaled to the action range.

TD3 wants ``a = clip(π(s) + N(0, (σ·scale)²), low, high)`` with ``scale = (high − low) / 2``
per dimension; TorchRL's ``AdditiveGaussianModule`` has one scalar std.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
    >>> spec = Bounded(low=torch.tensor([-2.0, 0.0]), high=torch.tensor([2.0, 1.0]))
    >>> noise = AdditiveGaussianExploration(spec, sigma=0.1)
    >>> td = TensorDict({"action": torch.zeros(1000, 2)}, [1000])
    >>> noisy = noise(td.clone())["action"]
    >>> bool((noisy[:, 1] >= 0).all() and (noisy[:, 0].abs() <= 2).all())
    True
    >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
    ...     bool(noise(td.clone())["action"].eq(0).all())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type

from td3_rl.modules.networks import action_bounds

__all__ = ["AdditiveGaussianExploration"]


class AdditiveGaussianExploration(TensorDictModuleBase):
    """Adds ``N(0, (sigma·half_range)²)`` to the action and clips it to the bounds of ``action_spec``.

    Active under ``ExplorationType.RANDOM`` (TorchRL's default while collecting), a no-op
    otherwise, so one policy module serves collection and evaluation. The paper's
    ``sigma`` is 0.1.
    """

    def __init__(self, action_spec: TensorSpec, sigma: float = 0.1, *, action_key="action") -> None:
        super().__init__()
        if not sigma >= 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        low, high = action_bounds(action_spec, action_key)
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        self.action_key = action_key
        self.sigma = float(sigma)
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("noise_std", (high - low) / 2 * self.sigma)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mode = exploration_type()
        if self.sigma > 0 and (mode is None or mode == ExplorationType.RANDOM):
            action = tensordict.get(self.action_key)
            noisy = torch.addcmul(action, torch.randn_like(action), self.noise_std)
            tensordict.set(self.action_key, torch.clamp(noisy, self.low, self.high))
        return tensordict
