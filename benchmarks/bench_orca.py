"""Benchmark: batched numpy ORCA (crowdsim.orca.solve) vs RVO2 (pyrvo) driven from Python.

Scenes are CrowdNav-like circle crossings (robot + 5 humans on a 4 m circle, +-0.5 m start noise, goals
opposite, radius 0.3 + 0.01, v_pref 1, dt 0.25, tau 5, neighbour dist 10, max neighbours 10), snapshotted
mid-episode (after 4-20 ORCA steps) so that velocities are non-zero and constraints are active.

Figures are agent-updates per second: one new velocity for one agent. For pyrvo, one simulator per scene
is built once; each step sets every agent's position, velocity and preferred velocity from Python, calls
do_step and reads the velocities back (what a batched environment must do with RVO2).

Run: ``python benchmarks/bench_orca.py [--batches 1 64 512] [--seconds 1.0]``
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from crowdsim import orca

N_AGENTS = 6
RADIUS = 0.3 + 0.01  # CrowdNav's ORCA padding
KW = dict(dt=0.25, time_horizon=5.0, neighbor_dist=10.0, max_neighbors=10, time_horizon_obst=5.0)


def _pref(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    d = goal - pos
    dist = np.hypot(d[..., 0], d[..., 1])[..., None]
    return np.where(dist > 1.0, d / np.maximum(dist, 1e-12), d)


def make_scenes(batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, velocities, pref_velocities), each (batch, 6, 2): mid-episode circle crossings."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0.0, 2 * np.pi, (batch, N_AGENTS))
    ang[:, 0] = -np.pi / 2  # the robot starts at (0, -4)
    pos = 4.0 * np.stack([np.cos(ang), np.sin(ang)], -1)
    pos[:, 1:] += rng.uniform(-0.5, 0.5, (batch, N_AGENTS - 1, 2))
    goal = -pos
    vel = np.zeros_like(pos)
    stop = rng.integers(4, 21, batch)
    for t in range(20):
        new = orca.solve(pos, vel, RADIUS, _pref(pos, goal), 1.0, **KW)
        go = (t < stop)[:, None, None]
        vel = np.where(go, new, vel)
        pos = np.where(go, pos + KW["dt"] * new, pos)
    return pos, vel, _pref(pos, goal)


def _best_rate(fn, updates_per_call: int, seconds: float) -> tuple[float, float]:
    """(agent-updates/s, seconds per call): best of several timing windows (robust to a busy machine)."""
    fn()
    calls = 1
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-6)
    calls = max(1, int(0.1 * seconds / one))
    best = np.inf
    deadline = time.perf_counter() + seconds
    while True:
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
        if time.perf_counter() > deadline:
            break
    return updates_per_call / best, best


def bench_numpy(pos, vel, pref, seconds: float, robot_only: bool = False) -> tuple[float, float]:
    update = None
    if robot_only:
        update = np.zeros(pos.shape[:2], dtype=bool)
        update[:, 0] = True
    n_updates = pos.shape[0] * (1 if robot_only else N_AGENTS)
    return _best_rate(
        lambda: orca.solve(pos, vel, RADIUS, pref, 1.0, update=update, **KW), n_updates, seconds
    )


def bench_pyrvo(pos, vel, pref, seconds: float):
    import pyrvo

    sims = []
    for b in range(pos.shape[0]):
        sim = pyrvo.RVOSimulator(KW["dt"], 10.0, 10, 5.0, 5.0, RADIUS, 1.0)
        for i in range(N_AGENTS):
            sim.add_agent(tuple(pos[b, i]), 10.0, 10, 5.0, 5.0, RADIUS, 1.0, tuple(vel[b, i]))
        sims.append(sim)
    pos_l, vel_l, pref_l = pos.tolist(), vel.tolist(), pref.tolist()
    out = np.empty_like(vel)

    def step() -> None:
        for b, sim in enumerate(sims):
            p, v, q = pos_l[b], vel_l[b], pref_l[b]
            for i in range(N_AGENTS):
                sim.set_agent_position(i, p[i])
                sim.set_agent_velocity(i, v[i])
                sim.set_agent_pref_velocity(i, q[i])
            sim.do_step()
            out[b] = [sim.get_agent_velocity(i).to_tuple() for i in range(N_AGENTS)]

    rate, per_call = _best_rate(step, pos.shape[0] * N_AGENTS, seconds)
    return rate, per_call, out.copy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 512])
    ap.add_argument("--seconds", type=float, default=1.0, help="timing budget per measurement")
    args = ap.parse_args()
    try:
        import pyrvo  # noqa: F401

        have_pyrvo = True
    except ImportError:
        have_pyrvo = False
    print(f"crowdsim.orca benchmark  numpy {np.__version__}  python {platform.python_version()}")
    print(f"{N_AGENTS} agents per scene (circle crossing, mid-episode), float64; pyrvo: {have_pyrvo}")
    header = (
        f"{'B':>5} {'orca ms/call':>13} {'orca upd/s':>12} {'pyrvo upd/s':>12} {'ratio':>7} {'max|dv|':>9}"
    )
    print(header)
    for batch in args.batches:
        pos, vel, pref = make_scenes(batch)
        rate, per_call = bench_numpy(pos, vel, pref, args.seconds)
        line = f"{batch:>5} {per_call * 1e3:>13.3f} {rate:>12,.0f}"
        if have_pyrvo:
            # pyrvo is float32: compare on float32-representable inputs
            p32, v32, q32 = (a.astype(np.float32).astype(np.float64) for a in (pos, vel, pref))
            rvo_rate, _, rvo_out = bench_pyrvo(p32, v32, q32, args.seconds)
            diff = np.abs(orca.solve(p32, v32, RADIUS, q32, 1.0, **KW) - rvo_out).max()
            line += f" {rvo_rate:>12,.0f} {rate / rvo_rate:>7.2f} {diff:>9.1e}"
        print(line)
    robot_rate, robot_call = bench_numpy(*make_scenes(args.batches[-1]), args.seconds, robot_only=True)
    print(
        f"robot-only update (update[:, 0]), B={args.batches[-1]}: {robot_call * 1e3:.3f} ms/call, "
        f"{robot_rate:,.0f} robot velocities/s"
    )


if __name__ == "__main__":
    main()
