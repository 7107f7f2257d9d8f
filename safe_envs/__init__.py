"""Gymnasium environments that reveal their control-affine plant: importing this package registers the ids.

``gym.make("CartSpring-v0")`` (or ``gym.make("safe_envs:CartSpring-v0")`` with no import) builds the paper's
relative-degree-6 cart-spring chain and ``gym.make("ElasticTwoLink-v0")`` its relative-degree-4 two-link arm with
series-elastic actuators; ``env.unwrapped.plant`` is each one's :class:`ControlAffinePlant`.
"""

from gymnasium.envs.registration import register

from safe_envs.base import PlantEnv, SampledModel
from safe_envs.cart_spring import CartSpringEnv, CartSpringParams, cart_spring_plant
from safe_envs.elastic_two_link import ElasticTwoLinkEnv, ElasticTwoLinkParams, elastic_two_link_plant
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES, PAPER_POLES
from safe_envs.plant import ControlAffinePlant
from safe_envs.randomisation import RandomParameters

__all__ = [
    "CART_SPRING_POLES",
    "CartSpringEnv",
    "CartSpringParams",
    "ControlAffinePlant",
    "ELASTIC_TWO_LINK_POLES",
    "ElasticTwoLinkEnv",
    "ElasticTwoLinkParams",
    "PAPER_POLES",
    "PlantEnv",
    "RandomParameters",
    "SampledModel",
    "cart_spring_plant",
    "elastic_two_link_plant",
]

# No max_episode_steps: each env truncates at its own `horizon` [s], because the step count derives from the
# horizon and the control period `dt`, both keyword arguments; a step count fixed here would drift from them.
register(id="CartSpring-v0", entry_point="safe_envs.cart_spring:CartSpringEnv")
register(id="ElasticTwoLink-v0", entry_point="safe_envs.elastic_two_link:ElasticTwoLinkEnv")
