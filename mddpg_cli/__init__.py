"""mddpg: DDPG, DDPG with adaptive parameter noise, and Multi-DDPG with parameter noise.

The paper: "Multi-DDPG with Parameter Noise Exploration". The docs' algorithm page
(docs/algorithm.md, "Implementation details") lists the choices made where the paper is
silent.
"""

__version__ = "0.1.0"
