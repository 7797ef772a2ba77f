"""Networks and exploration: actor, critic and critic-ensemble builders, Gaussian action noise."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {
    "make_actor": ".networks",
    "make_critic": ".networks",
    "make_critic_ensemble": ".networks",
    "action_bounds": ".networks",
    "MLP": ".networks",
    "EnsembleMLP": ".networks",
    "ScaleToBounds": ".networks",
    "AdditiveGaussianExploration": ".exploration",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
