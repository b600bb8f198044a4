"""Batched ORCA (optimal reciprocal collision avoidance), equivalent to one RVO2 ``doStep``.

:func:`solve` computes, for every agent of every environment of a batch, the new velocity that RVO2's
``RVOSimulator::doStep`` would give it (``computeNeighbors`` + ``computeNewVelocity``, all agents reading the
same snapshot), in float64, with numba-compiled kernels that follow RVO2's scalar code agent by agent.

Modules, after RVO2's concepts (van den Berg et al., "Reciprocal n-body collision avoidance", 2011;
snape/RVO2 ``Agent.cc``, ``KdTree.cc``, ``Obstacle.cc``):

- :mod:`~crowdsim.orca.obstacles`: :class:`Obstacles`, RVO2's obstacle vertex ring and kd-tree (with its edge
  splits, same vertex ids as RVO2);
- :mod:`~crowdsim.orca.neighbors`: agent and obstacle neighbour queries (RVO2's order, ties included);
- :mod:`~crowdsim.orca.lines`: the :class:`Line` record and the agent / obstacle ORCA lines;
- :mod:`~crowdsim.orca.linear_programs`: ``linear_program1/2/3``;
- :mod:`~crowdsim.orca.agent`: one agent's new velocity and the batch loop;
- :mod:`~crowdsim.orca.solver`: input checks and the entry point :func:`solve`.

For each agent A (position p, velocity v, radius r, preferred velocity v_pref, max speed s):

1. *Neighbours.* Static obstacle edges with A strictly on their right (outer) side and within distance
   ``time_horizon_obst * s + r``, sorted by distance (ties in the obstacle tree's traversal order); then other
   agents B closer than ``neighbor_dist`` (squared distance strictly smaller), sorted by distance (ties in
   agent order), at most ``max_neighbors``.
2. *ORCA lines.* Obstacle lines first, edge by edge (an edge whose velocity obstacle is already covered by
   earlier obstacle lines is skipped), with **full** responsibility; agent lines follow in neighbour order,
   each agent taking **half** of the correction.
3. *LP.* ``linear_program2`` finds the velocity closest to ``v_pref`` inside the speed disk that satisfies all
   lines; when it fails at line k, ``linear_program3`` minimises the maximum penetration of the agent lines
   from k on, keeping obstacle lines hard, exactly like RVO2 (``RVO_EPSILON = 1e-5``).

Equivalence with RVO2 and CrowdNav. Agent i's new velocity only depends on its own preferred velocity and
max speed and on everyone's positions, velocities and radii, so CrowdNav's per-agent one-step simulators
(self + observed others with preferred velocity 0) equal one centralised step, which is what :func:`solve`
computes; a batch gives bit-identical results to per-environment calls. ``visible`` lets agents ignore an
invisible robot (which still avoids them), and ``update`` restricts the work to the agents whose velocity is
wanted. CrowdNav's +0.01 m radius padding of its ORCA policy is the caller's business.

Precision. RVO2 computes in float32, this package in float64: given float32-representable inputs the lines
agree to ~1e-6 and velocities to ~1e-5, except for rare (~0.1 % in random dense crowds) LP3 solves whose
result is not determined by float32 arithmetic. Deliberate additions (RVO2 would produce NaN): a zero-length
relative vector in the collision branch falls back to pushing the agents apart; degenerate square roots are
clamped at 0 and divisions are guarded.

Compilation. The kernels are compiled by numba on first use and cached on disk (``cache=True``): the first
process after an install compiles them once (see the README for the wait), later processes load the cache.
"""

from crowdsim.orca.geometry import RVO_EPSILON
from crowdsim.orca.lines import Line
from crowdsim.orca.obstacles import Obstacles
from crowdsim.orca.solver import OrcaLines, kernel_settings, obstacle_arrays, orca_lines, solve

__all__ = [
    "RVO_EPSILON",
    "Line",
    "Obstacles",
    "OrcaLines",
    "kernel_settings",
    "obstacle_arrays",
    "orca_lines",
    "solve",
]
