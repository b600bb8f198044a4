"""Benchmark: compiled batched ORCA (crowdsim.orca.solve) vs RVO2 (pyrvo) driven from Python.

Scenes are CrowdNav-like circle crossings (robot + 5 humans on a 4 m circle, +-0.5 m start noise, goals
opposite, radius 0.3 + 0.01, v_pref 1, dt 0.25, tau 5, neighbour dist 10, max neighbours 10), snapshotted
mid-episode (after 4-20 ORCA steps) so that velocities are non-zero and constraints are active.

Figures are agent-updates per second: one new velocity for one agent. For pyrvo, one simulator per scene
is built once; each step sets every agent's position, velocity and preferred velocity from Python, calls
do_step and reads the velocities back (what a batched environment must do with RVO2).

A second table repeats B = 512 with a square pillar (0.6 m wide) in the middle of the circle (obstacle
lines, RVO2's obstacle kd-tree in pyrvo).

Times are wall-clock. Batches of ``crowdsim.orca.agent.PARALLEL_MIN_AGENTS`` agents or more (here B >= 342)
run on numba's threads (all cores by default; ``--threads 1`` for the serial kernel); pyrvo runs on one.

Run: ``python benchmarks/bench_orca.py [--batches 1 64 512] [--seconds 1.0] [--threads N] [--malloc-warmup]``

``--malloc-warmup`` allocates and frees one 4 MiB array first (glibc then keeps freed memory instead of
returning it to the OS); off by default because it is not what a fresh process sees.
"""

from __future__ import annotations

import argparse
import platform
import time

import numba
import numpy as np

from crowdsim import orca
from crowdsim.orca.agent import PARALLEL_MIN_AGENTS

N_AGENTS = 6
RADIUS = 0.3 + 0.01  # CrowdNav's ORCA padding
KW = dict(dt=0.25, time_horizon=5.0, neighbor_dist=10.0, max_neighbors=10, time_horizon_obst=5.0)
PILLAR = np.array([[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]])


def _pref(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    d = goal - pos
    dist = np.hypot(d[..., 0], d[..., 1])[..., None]
    return np.where(dist > 1.0, d / np.maximum(dist, 1e-12), d)


def make_scenes(
    batch: int, seed: int = 0, obstacles: orca.Obstacles | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
        new = orca.solve(pos, vel, RADIUS, _pref(pos, goal), 1.0, obstacles=obstacles, **KW)
        go = (t < stop)[:, None, None]
        vel = np.where(go, new, vel)
        pos = np.where(go, pos + KW["dt"] * new, pos)
    return pos, vel, _pref(pos, goal)


def _best_rates(fns, seconds: float) -> list[float]:
    """Best seconds per call of each function. Timing windows of the functions alternate until the budget is
    spent, so that a busy machine slows them alike; the best window of each is kept."""
    per_window = []
    for fn in fns:
        fn()
        t0 = time.perf_counter()
        fn()
        per_window.append(max(1, int(0.05 * seconds / max(time.perf_counter() - t0, 1e-6))))
    best = [np.inf] * len(fns)
    deadline = time.perf_counter() + seconds * len(fns)
    while time.perf_counter() < deadline:
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(per_window[k]):
                fn()
            best[k] = min(best[k], (time.perf_counter() - t0) / per_window[k])
    return best


def numpy_step(pos, vel, pref, robot_only: bool = False, obstacles=None):
    update = None
    if robot_only:
        update = np.zeros(pos.shape[:2], dtype=bool)
        update[:, 0] = True
    return lambda: orca.solve(pos, vel, RADIUS, pref, 1.0, update=update, obstacles=obstacles, **KW)


def pyrvo_step(pos, vel, pref, polygons=()):
    """One do_step per scene on prebuilt simulators, state set from and read back to Python."""
    import pyrvo

    sims = []
    for b in range(pos.shape[0]):
        sim = pyrvo.RVOSimulator(KW["dt"], 10.0, 10, 5.0, 5.0, RADIUS, 1.0)
        for i in range(N_AGENTS):
            sim.add_agent(tuple(pos[b, i]), 10.0, 10, 5.0, 5.0, RADIUS, 1.0, tuple(vel[b, i]))
        for poly in polygons:
            sim.add_obstacle([tuple(v) for v in poly])
        if len(polygons):
            sim.process_obstacles()
        sims.append(sim)
    pos_l, vel_l, pref_l = pos.tolist(), vel.tolist(), pref.tolist()
    out = np.empty_like(vel)

    def step() -> np.ndarray:
        for b, sim in enumerate(sims):
            p, v, q = pos_l[b], vel_l[b], pref_l[b]
            for i in range(N_AGENTS):
                sim.set_agent_position(i, p[i])
                sim.set_agent_velocity(i, v[i])
                sim.set_agent_pref_velocity(i, q[i])
            sim.do_step()
            out[b] = [sim.get_agent_velocity(i).to_tuple() for i in range(N_AGENTS)]
        return out

    return step


def _row(batch: int, seconds: float, have_pyrvo: bool, polygons=()) -> str:
    obstacles = orca.Obstacles(polygons) if len(polygons) else None
    pos, vel, pref = make_scenes(batch, obstacles=obstacles)
    # pyrvo is float32: both run on float32-representable inputs
    pos, vel, pref = (a.astype(np.float32).astype(np.float64) for a in (pos, vel, pref))
    ours = numpy_step(pos, vel, pref, obstacles=obstacles)
    n_upd = batch * N_AGENTS
    if not have_pyrvo:
        (t_ours,) = _best_rates([ours], seconds)
        return f"{batch:>5} {t_ours * 1e3:>13.3f} {n_upd / t_ours:>12,.0f}"
    theirs = pyrvo_step(pos, vel, pref, polygons)
    t_ours, t_theirs = _best_rates([ours, theirs], seconds)
    diff = np.abs(ours() - theirs()).max(-1)
    return (
        f"{batch:>5} {t_ours * 1e3:>13.3f} {n_upd / t_ours:>12,.0f} {n_upd / t_theirs:>12,.0f}"
        f" {t_theirs / t_ours:>7.2f} {diff.max():>9.1e} {(diff > 1e-4).mean():>8.2%}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 512])
    ap.add_argument("--seconds", type=float, default=1.0, help="timing budget per measurement")
    ap.add_argument("--malloc-warmup", action="store_true", help="allocate and free a 4 MiB array first")
    ap.add_argument("--threads", type=int, default=None, help="numba threads of large batches (default: all)")
    args = ap.parse_args()
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    if args.malloc_warmup:
        np.ones(1 << 19).sum()
    try:
        import pyrvo  # noqa: F401

        have_pyrvo = True
    except ImportError:
        have_pyrvo = False
    print(
        f"crowdsim.orca benchmark  numba {numba.__version__}  python {platform.python_version()}"
        f"  numba threads {numba.get_num_threads()} (batches of >= {PARALLEL_MIN_AGENTS} agents)"
    )
    print(f"{N_AGENTS} agents per scene (circle crossing, mid-episode), float64; pyrvo: {have_pyrvo}")
    print("ratio = orca / pyrvo agent-updates/s; max|dv|, >1e-4: agreement with pyrvo on the timed scenes")
    header = (
        f"{'B':>5} {'orca ms/call':>13} {'orca upd/s':>12} {'pyrvo upd/s':>12} {'ratio':>7} {'max|dv|':>9}"
    )
    print(header + f" {'>1e-4':>8}")
    for batch in args.batches:
        print(_row(batch, args.seconds, have_pyrvo))
    big = args.batches[-1]
    print(f"with a square pillar (obstacle lines), B={big}:")
    print(_row(big, args.seconds, have_pyrvo, [PILLAR]))
    (robot_call,) = _best_rates([numpy_step(*make_scenes(big), robot_only=True)], args.seconds)
    print(
        f"robot-only update (update[:, 0]), B={big}: {robot_call * 1e3:.3f} ms/call, "
        f"{big / robot_call:,.0f} robot velocities/s"
    )


if __name__ == "__main__":
    main()
