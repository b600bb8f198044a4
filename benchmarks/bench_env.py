"""Simulator throughput against a CrowdNav-semantics reference loop on RVO2 (pyrvo), measured in the same run.

The reference is what a CrowdNav-style environment does per step, in plain Python: every agent (robot and 5
humans) owns a persistent RVO2 simulator (CrowdNav's ``policy/orca.py``) whose agents' positions, velocities
and preferred velocities are overwritten every step before ``doStep``; the robot is driven by ORCA too; the
episode logic (swept robot-human collision check, goal test, timeout, CrowdNav's reward) runs on Python
floats. Its episodes start from the same test cases as ours.

Rows (env-steps per second; ratio = against the reference loop):

- one ``CrowdNavEnv`` driven by ``ORCAPolicy`` (observation -> predict -> step, as a user's loop does);
- ``CrowdNavVectorEnv`` at B = 1, 64, 512 driven by ``ORCAPolicy`` on the batched observation;
- a 500-case ORCA evaluation of circle crossing (``crowdsim.rollout.rollout``) against the reference loop
  over the same 500 cases;
- the obstacle scenarios (pillar crossing, corridor): ``CrowdNavVectorEnv`` at B = 64 and 512 driven by
  ``ORCAPolicy``, against the same env with pymunk stepping and casting every world on every step
  (``crowdsim.proximity.PROXIMITY_MARGIN = inf``, the world before the proximity check), same episodes.

Rates are per second of this process's CPU time (the machine may be shared), rows taking turns over
``--rounds`` rounds, best kept; a second column gives them per second of wall-clock time, in which the vector
env's large batches (``crowdsim.orca.agent.PARALLEL_MIN_AGENTS`` agents or more: B >= 342 here) gain from
numba's threads (``--threads``; default all cores) and CPU time does not. The reference loop runs on one
thread. Run: ``python benchmarks/bench_env.py [--seconds 6] [--rounds 3] [--cases 500] [--threads N]``.
"""

from __future__ import annotations

import argparse
import math
import time
from contextlib import contextmanager

import numba

from crowdsim import CrowdNavEnv, CrowdNavVectorEnv, ORCAPolicy, proximity
from crowdsim.batch import CrowdBatch
from crowdsim.env import build_config
from crowdsim.rollout import case_seeds, rollout

# CrowdNav's ORCA settings (policy/orca.py) and episode constants (crowd_sim.py)
NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST = 10.0, 10, 5.0, 5.0
PADDING = 0.01
TIME_STEP, TIME_LIMIT = 0.25, 30.0
DISCOMFORT_DIST, SUCCESS_REWARD, COLLISION_PENALTY = 0.2, 1.0, -0.25


class ReferenceEpisode:
    """One CrowdNav circle-crossing episode on pyrvo, all logic in Python (robot = agent 0, ORCA-driven)."""

    def __init__(self, case_seed: int) -> None:
        import pyrvo

        layout = CrowdBatch(build_config("circle_crossing")).generate(case_seed)
        self.pos = [tuple(map(float, layout.robot_start))] + [
            tuple(map(float, p)) for p in layout.human_starts
        ]
        self.goals = [tuple(map(float, layout.robot_goal))] + [
            tuple(map(float, g)) for g in layout.human_goals
        ]
        self.radii = [float(layout.robot_radius)] + [float(r) for r in layout.human_radii]
        self.v_prefs = [float(layout.robot_v_pref)] + [float(v) for v in layout.human_v_prefs]
        self.vel = [(0.0, 0.0)] * len(self.pos)
        self.time = 0.0
        # one persistent simulator per agent: itself first, then the others (CrowdNav's per-agent ORCA)
        self.sims = []
        n = len(self.pos)
        for me in range(n):
            sim = pyrvo.RVOSimulator(
                TIME_STEP, NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST, 0.3, 1.0
            )
            order = [me] + [j for j in range(n) if j != me]
            for k, j in enumerate(order):
                speed = self.v_prefs[me] if k == 0 else 1.0
                sim.add_agent(
                    self.pos[j], NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST,
                    self.radii[j] + PADDING, speed, self.vel[j],
                )  # fmt: skip
            self.sims.append((sim, order))

    def _orca_velocity(self, me: int) -> tuple[float, float]:
        sim, order = self.sims[me]
        for k, j in enumerate(order):
            sim.set_agent_position(k, self.pos[j])
            sim.set_agent_velocity(k, self.vel[j])
            sim.set_agent_pref_velocity(k, (0.0, 0.0))
        gx, gy = self.goals[me][0] - self.pos[me][0], self.goals[me][1] - self.pos[me][1]
        norm = math.hypot(gx, gy)
        sim.set_agent_pref_velocity(0, (gx / norm, gy / norm) if norm > 1.0 else (gx, gy))
        sim.do_step()
        return sim.get_agent_velocity(0).to_tuple()

    def step(self) -> tuple[float, bool, str]:
        """One env step; returns (reward, done, outcome)."""
        actions = [self._orca_velocity(i) for i in range(len(self.pos))]
        (rx, ry), (vx, vy) = self.pos[0], actions[0]
        dmin = math.inf
        collision = False
        for j in range(1, len(self.pos)):
            px, py = self.pos[j][0] - rx, self.pos[j][1] - ry
            ex = px + (self.vel[j][0] - vx) * TIME_STEP
            ey = py + (self.vel[j][1] - vy) * TIME_STEP
            sx, sy = ex - px, ey - py
            length_sq = sx * sx + sy * sy
            t = 0.0 if length_sq == 0 else max(0.0, min(1.0, -(px * sx + py * sy) / length_sq))
            closest = math.hypot(px + t * sx, py + t * sy) - self.radii[j] - self.radii[0]
            collision |= closest < 0
            dmin = min(dmin, closest)
        nx, ny = rx + vx * TIME_STEP, ry + vy * TIME_STEP
        reached = math.hypot(nx - self.goals[0][0], ny - self.goals[0][1]) < self.radii[0]
        if self.time >= TIME_LIMIT - 1:
            reward, done, outcome = 0.0, True, "timeout"
        elif collision:
            reward, done, outcome = COLLISION_PENALTY, True, "collision"
        elif reached:
            reward, done, outcome = SUCCESS_REWARD, True, "success"
        elif dmin < DISCOMFORT_DIST:
            reward, done, outcome = (dmin - DISCOMFORT_DIST) * 0.5 * TIME_STEP, False, "running"
        else:
            reward, done, outcome = 0.0, False, "running"
        self.pos = [
            (p[0] + a[0] * TIME_STEP, p[1] + a[1] * TIME_STEP) for p, a in zip(self.pos, actions, strict=True)
        ]
        self.vel = actions
        self.time += TIME_STEP
        return reward, done, outcome


def reference_stepper():
    """A stepper over consecutive test cases of the reference loop: each call runs one env step."""
    state = {"case": 1000}
    state["episode"] = ReferenceEpisode(1000)

    def step() -> int:
        _, done, _ = state["episode"].step()
        if done:
            state["case"] += 1
            state["episode"] = ReferenceEpisode(state["case"])
        return 1

    return step


def reference_evaluation(n_cases: int) -> tuple[list[str], list[float]]:
    outcomes, times = [], []
    for seed in case_seeds(n_cases):
        episode = ReferenceEpisode(seed)
        done = False
        while not done:
            _, done, outcome = episode.step()
        outcomes.append(outcome)
        times.append(episode.time)
    return outcomes, times


def single_env_stepper():
    env, policy = CrowdNavEnv(), ORCAPolicy()
    state = {"obs": env.reset(seed=1000)[0]}

    def step() -> int:
        action, _ = policy.predict(state["obs"])
        state["obs"], _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            state["obs"], _ = env.reset()
        return 1

    return step


def vector_env_stepper(num_envs: int, scenario: str = "circle_crossing"):
    venv, policy = CrowdNavVectorEnv(num_envs, scenario), ORCAPolicy()
    state = {"obs": venv.reset(seed=1000)[0]}

    def step() -> int:
        actions, _ = policy.predict(state["obs"])
        state["obs"], *_ = venv.step(actions)
        return num_envs

    return step


@contextmanager
def pymunk_every_step():
    """Every world stepped and cast by pymunk, as before the proximity check."""
    margin, proximity.PROXIMITY_MARGIN = proximity.PROXIMITY_MARGIN, math.inf
    try:
        yield
    finally:
        proximity.PROXIMITY_MARGIN = margin


def obstacle_rows(seconds: float, rounds: int) -> None:
    """Env-steps per wall-second of the obstacle scenarios' vector env, proximity check on and off, in turns."""
    print(
        "obstacle scenarios, CrowdNavVectorEnv + ORCAPolicy (steps/wall-s; pymunk every step = the reference)"
    )
    for scenario in ("pillar_crossing", "corridor"):
        for num_envs in (64, 512):
            # two envs on the same seeds: the rows take turns on identical episodes
            near, every = vector_env_stepper(num_envs, scenario), vector_env_stepper(num_envs, scenario)
            best = [0.0, 0.0]
            for _ in range(rounds):
                best[0] = max(best[0], rates(near, seconds / rounds)[1])
                with pymunk_every_step():
                    best[1] = max(best[1], rates(every, seconds / rounds)[1])
            print(
                f"  {scenario:16s} B={num_envs:<4d} pymunk near obstacles {best[0]:9.0f}   every step {best[1]:9.0f}"
                f"   {best[0] / best[1]:5.2f}x"
            )


def rates(step, seconds: float) -> tuple[float, float]:
    """Env-steps per second of this process's CPU time (the machine may be shared; CPU time is ours) and per
    second of wall-clock time."""
    steps = 0
    start, wall = time.process_time(), time.perf_counter()
    while (spent := time.process_time() - start) < seconds:
        steps += step()
    return steps / spent, steps / (time.perf_counter() - wall)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="timing budget per throughput row")
    ap.add_argument("--cases", type=int, default=500, help="cases of the evaluation rows")
    ap.add_argument("--rounds", type=int, default=3, help="rows take turns this many times; best rate kept")
    ap.add_argument("--threads", type=int, default=None, help="numba threads of large batches (default: all)")
    args = ap.parse_args()
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    rows = {
        "reference loop (CrowdNav logic on pyrvo)": reference_stepper(),
        "CrowdNavEnv + ORCAPolicy": single_env_stepper(),
    }
    for num_envs in (1, 64, 512):
        rows[f"CrowdNavVectorEnv B={num_envs} + ORCAPolicy"] = vector_env_stepper(num_envs)
    for step in rows.values():
        rates(step, 0.2)  # warm-up: loads the compiled kernels
    # rows take turns, so a change in the machine's load reaches all of them
    best = {label: [0.0, 0.0] for label in rows}
    for _ in range(args.rounds):
        for label, step in rows.items():
            for k, rate in enumerate(rates(step, args.seconds / args.rounds)):
                best[label][k] = max(best[label][k], rate)
    ref_cpu, ref_wall = next(iter(best.values()))
    print(f"numba threads {numba.get_num_threads()}; best of {args.rounds} rounds")
    print(f"{'':44s} {'steps/CPU-s':>12s} {'ratio':>7s} {'steps/wall-s':>13s} {'ratio':>7s}")
    for label, (cpu, wall) in best.items():
        print(f"{label:44s} {cpu:12.0f} {cpu / ref_cpu:6.2f}x {wall:13.0f} {wall / ref_wall:6.2f}x")
    cpu = time.process_time()
    ref_outcomes, ref_times = reference_evaluation(args.cases)
    ref_s = time.process_time() - cpu
    cpu, wall = time.process_time(), time.perf_counter()
    episodes = rollout(ORCAPolicy(), case_seeds(args.cases), env_kwargs={"scenario": "circle_crossing"})
    ours_s, ours_wall = time.process_time() - cpu, time.perf_counter() - wall
    same = sum(
        a == e.outcome and abs(t - e.time) < 1e-6
        for a, t, e in zip(ref_outcomes, ref_times, episodes, strict=True)
    )
    print(
        f"{args.cases}-case ORCA evaluation, circle crossing: reference {ref_s:.2f} s (CPU), rollout {ours_s:.2f} s"
        f" CPU ({ref_s / ours_s:.2f}x), {ours_wall:.2f} s wall ({ref_s / ours_wall:.2f}x); same outcome and time in"
        f" {same}/{args.cases} cases"
    )
    obstacle_rows(args.seconds, args.rounds)


if __name__ == "__main__":
    main()
