"""crowdsim: a CrowdNav-faithful crowd navigation simulator (pymunk world, batched RVO2-equivalent ORCA).

Importing the package registers the gymnasium environments:

========================================  ====================================================
``crowdsim/CircleCrossing-v0``            the paper's test scenario (5 humans, circle radius 4 m)
``crowdsim/SquareCrossing-v0``            the paper's training scenario (5 humans, width 20 m)
``crowdsim/DenseCircleCrossing-v0``       circle crossing with 10 humans
``crowdsim/PillarCrossing-v0``            circle crossing around a central pillar (static obstacle)
``crowdsim/Corridor-v0``                  two-way pedestrian traffic between two walls
========================================  ====================================================

Each also has a vector entry point: ``gymnasium.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``
gives a :class:`~crowdsim.vector.CrowdNavVectorEnv` that steps all B episodes with one ORCA call.
crowdsim needs numpy, pymunk and gymnasium only (no torch).
"""

from gymnasium.envs.registration import register, registry

from crowdsim.env import CrowdNavEnv
from crowdsim.policies import LinearPolicy, ORCAPolicy
from crowdsim.scenarios import CircleCrossing, Corridor, Layout, PillarCrossing, Scenario, SquareCrossing
from crowdsim.vector import CrowdNavVectorEnv

__version__ = "0.1.0"

#: env id -> CrowdNavEnv options
ENV_SPECS: dict[str, dict] = {
    "crowdsim/CircleCrossing-v0": {"scenario": "circle_crossing"},
    "crowdsim/SquareCrossing-v0": {"scenario": "square_crossing"},
    "crowdsim/DenseCircleCrossing-v0": {"scenario": "circle_crossing", "human_num": 10},
    "crowdsim/PillarCrossing-v0": {"scenario": "pillar_crossing"},
    "crowdsim/Corridor-v0": {"scenario": "corridor"},
}

for _env_id, _kwargs in ENV_SPECS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="crowdsim.env:CrowdNavEnv",
            vector_entry_point="crowdsim.vector:CrowdNavVectorEnv",
            kwargs=dict(_kwargs),
        )

__all__ = [
    "ENV_SPECS",
    "CircleCrossing",
    "Corridor",
    "CrowdNavEnv",
    "CrowdNavVectorEnv",
    "Layout",
    "LinearPolicy",
    "ORCAPolicy",
    "PillarCrossing",
    "Scenario",
    "SquareCrossing",
]
