"""Networks and exploration: actor, critic and critic-ensemble builders, Gaussian action noise."""

from td3_rl._lazy import lazy_exports

_BUILDERS = ["make_actor", "make_critic", "make_critic_ensemble", "action_bounds"]
_LAYERS = ["MLP", "EnsembleMLP", "ScaleToBounds"]
_EXPORTS = {**dict.fromkeys(_BUILDERS + _LAYERS, ".networks"), "AdditiveGaussianExploration": ".exploration"}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
