"""The learning agent (paper Appendix C): action distributions, recurrent actor-critics, and PPO's loss and update."""

from sfl_cli.agents.distributions import Categorical, DiagGaussian
from sfl_cli.agents.networks import JaxNavActorCritic, MinigridActorCritic, VectorActorCritic, XLandActorCritic
from sfl_cli.agents.ppo import Transition, gae, loss_fn, make_optimizer, update

__all__ = [
    "Categorical",
    "DiagGaussian",
    "JaxNavActorCritic",
    "MinigridActorCritic",
    "Transition",
    "VectorActorCritic",
    "XLandActorCritic",
    "gae",
    "loss_fn",
    "make_optimizer",
    "update",
]
