"""The paper's constants (Nguyen & Sreenath 2016, Sec. IV; ``shared/REPRODUCTION.md``), defined here once.

The physical parameters are the defaults of :class:`safe_envs.CartSpringParams` and
:class:`safe_envs.ElasticTwoLinkParams`; the CLF-QP's settings are ``agents.clf_qp.PAPER_CLF_SETTINGS``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CART_SPRING_POLES", "ELASTIC_TWO_LINK_POLES", "PAPER_POLES"]

#: p_b = -0.12 [10 11 12 13 14 15] (Sec. IV.A), computed as the paper writes it (the last bits differ from the
#: decimal literals -1.32 and -1.8; every generated table used these).
CART_SPRING_POLES: tuple[float, ...] = tuple((-0.12 * np.arange(10, 16)).tolist())
#: p_b = -[5 5.5 6 10] (Sec. IV.B).
ELASTIC_TWO_LINK_POLES: tuple[float, ...] = (-5.0, -5.5, -6.0, -10.0)
#: The ECBF poles of each environment, by id.
PAPER_POLES: dict[str, tuple[float, ...]] = {"CartSpring-v0": CART_SPRING_POLES,
                                             "ElasticTwoLink-v0": ELASTIC_TWO_LINK_POLES}
