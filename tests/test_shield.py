"""SwitchingShield, SwitchingPolicy, HysteresisSwitch and RandomSwitch: SB3 integration, fail safe, switch logic."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers import FlattenObservation
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import crowdsim  # noqa: F401  (registers the envs)
from crowdsim.policies import ORCAPolicy
from crowdsim.rollout import case_seeds, rollout
from sb3_crowdswitch import AWAC, FlowAdministrator, RandomSwitch, SwitchingPolicy, SwitchingShield
from sb3_crowdswitch.flows import SETTINGS
from sb3_crowdswitch.shield import HysteresisSwitch

torch.set_num_threads(1)

ENV_ID = "crowdsim/CircleCrossing-v0"
TINY_FLOW = dict(depth=1, hidden=16, heads=2, max_epochs=3, batch_size=64, patience=2)
TINY_NET = dict(net_arch=[16])


class ScriptedAdmin:
    """Administrator returning scores from a script (one per call), threshold 0.5."""

    threshold = 0.5

    def __init__(self, scores, exit_threshold=None, min_dwell=1):
        self.scores = list(scores)
        self.calls = 0
        if exit_threshold is not None:
            self.exit_threshold = exit_threshold
        self.min_dwell = min_dwell

    def score(self, observation):
        value = self.scores[min(self.calls, len(self.scores) - 1)]
        self.calls += 1
        batch = np.ndim(observation["humans"]) == 3
        return np.full(len(observation["humans"]), value) if batch else np.float64(value)


class RaisingAdmin:
    threshold = 0.5

    def score(self, observation):
        raise RuntimeError("model exploded")


class NaNObservation(gym.Wrapper):
    """Puts NaN into one human's position on step ``at``."""

    def __init__(self, env, at=2):
        super().__init__(env)
        self.at, self.t = at, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        if self.t == self.at:
            obs = {k: v.copy() for k, v in obs.items()}
            obs["humans"][0, 0] = np.nan
        return obs, r, term, trunc, info


class BrokenFallback:
    def __init__(self, mode):
        self.mode = mode

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if self.mode == "raise":
            raise RuntimeError("cannot plan")
        batch = np.asarray(observation["robot"]).reshape(-1, 6).shape[0]
        return np.full((batch, 2), np.nan, dtype=np.float32), None


@pytest.fixture(scope="module")
def minari_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        yield root


@pytest.fixture(scope="module")
def dataset(minari_path):
    from sb3_crowdswitch.datasets import collect

    return collect("crowdsim/SquareCrossing-v0", 6)


@pytest.fixture(scope="module")
def flow_admin(dataset):
    return FlowAdministrator(**TINY_FLOW).fit(dataset)


def run_episode(env, act, seed=1000, max_steps=400):
    obs, info = env.reset(seed=seed)
    infos = [info]
    for _ in range(max_steps):
        obs, _, term, trunc, info = env.step(act(obs))
        infos.append(info)
        if term or trunc:
            break
    return infos


def assert_shield_info(info):
    shield = info["shield"]
    assert isinstance(shield["active"], bool) and isinstance(shield["score"], float)
    assert isinstance(shield["threshold"], float)


# ---------------------------------------------------------------------------------------- switch logic
def test_memoryless_switch_follows_eq_9():
    switch = HysteresisSwitch(0.5)
    scores = [0.1, 0.6, 0.5, 0.7, 0.2]
    assert [bool(switch.update([s])[0]) for s in scores] == [False, True, False, True, False]
    assert switch.memoryless and switch.switches[0] == 4


def test_hysteresis_and_dwell():
    switch = HysteresisSwitch(enter_threshold=1.0, exit_threshold=0.0, min_dwell=1)
    scores = [0.5, 1.5, 0.5, 0.5, -0.5, 0.5, 1.2]
    # enters above 1, stays while above 0, leaves at <= 0, does not re-enter at 0.5
    assert [bool(switch.update([s])[0]) for s in scores] == [False, True, True, True, False, False, True]
    dwell = HysteresisSwitch(enter_threshold=1.0, min_dwell=3)
    scores = [2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]
    # each take-over lasts at least 3 steps, then control returns as soon as the score allows
    assert [bool(dwell.update([s])[0]) for s in scores] == [True, True, True, False, True, True, True, False]
    assert dwell.fallback_steps[0] == 6


def test_switch_rows_are_independent_and_reset_per_row():
    switch = HysteresisSwitch(1.0, 0.0, min_dwell=2, batch_size=3)
    np.testing.assert_array_equal(switch.update([2.0, 0.5, 2.0]), [True, False, True])
    switch.reset(np.array([False, False, True]))
    np.testing.assert_array_equal(switch.update([0.5, 0.5, 0.5]), [True, False, False])
    # row 0 has dwelt 2 steps and leaves; NaN or a forced row goes to the fallback and restarts the dwell
    np.testing.assert_array_equal(
        switch.update([-1.0, np.nan, 0.5], force=[False, False, True]), [False, True, True]
    )
    np.testing.assert_array_equal(switch.update([-1.0, -1.0, -1.0]), [False, True, True])
    np.testing.assert_array_equal(switch.update([-1.0, -1.0, -1.0]), [False, False, False])


def test_plan_then_commit_is_update_and_peek_changes_nothing():
    planned, updated = HysteresisSwitch(1.0, 0.0, min_dwell=2, batch_size=3), HysteresisSwitch(1.0, 0.0, 2, 3)
    steps = [([2.0, 0.5, 2.0], None), ([0.5, np.nan, -1.0], [False, False, True]), ([-1.0] * 3, None)]
    for scores, force in steps:
        np.testing.assert_array_equal(planned.peek(scores, force), planned.peek(scores, force))
        np.testing.assert_array_equal(
            planned.commit(planned.plan(scores, force)), updated.update(scores, force)
        )
        for name in ("active", "held", "switches", "fallback_steps"):
            np.testing.assert_array_equal(getattr(planned, name), getattr(updated, name))


def test_shield_and_policy_share_their_switching_options():
    admin = ScriptedAdmin([0.0], exit_threshold=0.2, min_dwell=3)
    options = dict(fallback=ORCAPolicy(), threshold=0.4, exit_threshold=0.1, min_dwell=2, triggers=[])
    shield = SwitchingShield(gym.make(ENV_ID), admin, **options)
    policy = SwitchingPolicy(ORCAPolicy(), admin, **options)
    for parts in (shield, policy):
        assert (parts.threshold, parts.exit_threshold, parts.switch.min_dwell) == (0.4, 0.1, 2)
        assert parts.fallback is options["fallback"] and parts.trigger_names == ()
    # the administrator's hysteresis is the default; the options are keywords only
    assert SwitchingPolicy(ORCAPolicy(), admin).switch.min_dwell == 3
    assert SwitchingShield(gym.make(ENV_ID), admin).exit_threshold == 0.2
    with pytest.raises(TypeError):
        SwitchingPolicy(ORCAPolicy(), admin, ORCAPolicy())
    with pytest.raises(TypeError, match="treshold"):
        SwitchingShield(gym.make(ENV_ID), admin, treshold=0.3)


def test_switch_validates_settings():
    with pytest.raises(ValueError, match="exit_threshold"):
        HysteresisSwitch(0.0, exit_threshold=1.0)
    with pytest.raises(ValueError, match="min_dwell"):
        HysteresisSwitch(0.0, min_dwell=0)
    with pytest.raises(ValueError, match="fitted"):
        SwitchingShield(gym.make(ENV_ID), FlowAdministrator(**TINY_FLOW))


def test_thresholds_come_from_the_administrator_unless_given(flow_admin):
    env = gym.make(ENV_ID)
    shield = SwitchingShield(env, flow_admin)
    assert shield.threshold == flow_admin.threshold and shield.exit_threshold == flow_admin.exit_threshold
    assert shield.switch.min_dwell == flow_admin.min_dwell
    explicit = SwitchingShield(env, flow_admin, threshold=3.0)
    assert explicit.threshold == explicit.exit_threshold == 3.0
    paper = flow_admin.configure(**SETTINGS["paper"])
    assert SwitchingShield(env, paper).switch.memoryless
    assert not SwitchingShield(env, flow_admin).switch.memoryless  # the calibrated default has hysteresis


# --------------------------------------------------------------------------------------------- shield
def test_shield_is_a_wrapper_with_info_each_step(flow_admin):
    shield = SwitchingShield(gym.make(ENV_ID), flow_admin)
    assert isinstance(shield, gym.Wrapper) and isinstance(shield, gym.utils.RecordConstructorArgs)
    assert shield.spec.additional_wrappers[-1].name == "SwitchingShield"  # gymnasium records the wrapper
    infos = run_episode(shield, lambda obs: np.array([1.0, 0.0], dtype=np.float32))
    for info in infos:
        assert_shield_info(info)
    assert infos[-1]["shield"]["fallback_steps"] == sum(i["shield"]["active"] for i in infos[1:])
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        SwitchingShield(gym.make(ENV_ID), flow_admin).step(np.zeros(2, dtype=np.float32))


def test_shield_executes_fallback_when_active_and_agent_otherwise():
    admin = ScriptedAdmin([0.0, 1.0, 0.0])
    shield = SwitchingShield(gym.make(ENV_ID), admin)
    obs, info = shield.reset(seed=1000)
    assert info["shield"]["active"] is False
    agent = np.array([0.3, -0.2], dtype=np.float32)
    _, _, _, _, info = shield.step(agent)  # decided on the reset observation (score 0)
    assert not info["shield"]["active"]
    np.testing.assert_allclose(info["shield"]["executed_action"], agent)
    last = shield.last_observation
    _, _, _, _, info = shield.step(agent)  # decided on a score of 1 > 0.5
    assert info["shield"]["active"] and info["shield"]["score"] == 1.0
    np.testing.assert_allclose(info["shield"]["executed_action"], ORCAPolicy().predict(last)[0], atol=1e-6)
    np.testing.assert_allclose(info["shield"]["proposed_action"], agent)


def test_shield_never_mutates_the_callers_action():
    shield = SwitchingShield(gym.make(ENV_ID), ScriptedAdmin([0.0, 1.0] * 50))
    shield.reset(seed=1001)
    for _ in range(6):
        action = np.array([5.0, -3.0], dtype=np.float32)  # out of the Box: the shield clips a copy
        before = action.copy()
        executed = shield.action(action)
        assert executed is not action
        _, _, _, _, info = shield.step(action)
        np.testing.assert_array_equal(action, before)
        assert info["shield"]["executed_action"] is not action


def test_shield_goes_before_observation_flattening(flow_admin):
    with pytest.raises(ValueError, match="before|first"):
        SwitchingShield(FlattenObservation(gym.make(ENV_ID)), flow_admin)
    flat = FlattenObservation(SwitchingShield(gym.make(ENV_ID), flow_admin))
    obs, info = flat.reset(seed=1000)
    assert obs.ndim == 1 and "shield" in info


def test_failsafe_on_non_finite_observation(flow_admin):
    shield = SwitchingShield(NaNObservation(gym.make(ENV_ID), at=2), flow_admin, threshold=1e9)
    infos = run_episode(shield, lambda obs: np.array([1.0, 0.0], dtype=np.float32), max_steps=4)
    # step 2 returned a NaN observation, so step 3 was decided fail-safe on it and ORCA stopped the robot
    assert not infos[2]["shield"]["active"]
    assert infos[3]["shield"]["active"] and infos[3]["shield"]["failsafe"]
    assert np.isnan(infos[3]["shield"]["score"])
    np.testing.assert_array_equal(infos[3]["shield"]["executed_action"], [0.0, 0.0])


def test_failsafe_on_administrator_error():
    shield = SwitchingShield(gym.make(ENV_ID), RaisingAdmin())
    with pytest.warns(RuntimeWarning, match="exploded"):
        _, info = shield.reset(seed=1000)
    assert info["shield"]["active"] and info["shield"]["failsafe"] and "exploded" in info["shield"]["error"]
    with pytest.warns(RuntimeWarning):
        _, _, _, _, info = shield.step(np.array([1.0, 0.0], dtype=np.float32))
    assert info["shield"]["active"] and np.isfinite(info["shield"]["executed_action"]).all()


def test_failsafe_on_non_finite_proposed_action():
    shield = SwitchingShield(gym.make(ENV_ID), ScriptedAdmin([0.0]))
    shield.reset(seed=1000)
    _, _, _, _, info = shield.step(np.array([np.nan, 0.0], dtype=np.float32))
    assert info["shield"]["active"] and info["shield"]["failsafe"]
    assert np.isfinite(info["shield"]["executed_action"]).all()


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_fallback_that_cannot_plan_stops_the_robot(mode):
    shield = SwitchingShield(gym.make(ENV_ID), ScriptedAdmin([1.0]), fallback=BrokenFallback(mode))
    shield.reset(seed=1000)
    with pytest.warns(RuntimeWarning) if mode == "raise" else _nullcontext():
        _, _, _, _, info = shield.step(np.array([1.0, 0.0], dtype=np.float32))
    assert info["shield"]["fallback_failed"]
    np.testing.assert_array_equal(info["shield"]["executed_action"], [0.0, 0.0])


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_shield_hysteresis_and_dwell_in_the_env():
    admin = ScriptedAdmin([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], min_dwell=3)
    shield = SwitchingShield(gym.make(ENV_ID), admin)
    infos = run_episode(shield, lambda obs: np.array([0.5, 0.0], dtype=np.float32), max_steps=5)
    assert [i["shield"]["active"] for i in infos[1:]] == [False, True, True, True, False]
    assert infos[-1]["shield"]["switches"] == 2


# --------------------------------------------------------------------------------------- SB3 models
def shielded_vec_env(admin, n=2):
    return DummyVecEnv([lambda: SwitchingShield(gym.make(ENV_ID), admin) for _ in range(n)])


def test_shield_around_ppo_inside_a_vec_env(flow_admin):
    env = shielded_vec_env(flow_admin)
    model = PPO(
        "MultiInputPolicy", env, n_steps=16, batch_size=16, n_epochs=1, policy_kwargs=dict(TINY_NET), seed=0
    )
    model.learn(32)
    obs = env.reset()
    for _ in range(5):
        obs, _, _, infos = env.step(model.predict(obs, deterministic=True)[0])
        assert all("shield" in info for info in infos)


def test_shield_around_sac(flow_admin):
    env = SwitchingShield(gym.make(ENV_ID), flow_admin)
    model = SAC(
        "MultiInputPolicy",
        env,
        learning_starts=8,
        batch_size=8,
        buffer_size=100,
        policy_kwargs=dict(TINY_NET),
        seed=0,
    )
    model.learn(12)
    infos = run_episode(env, lambda obs: model.predict(obs, deterministic=True)[0], max_steps=10)
    for info in infos:
        assert_shield_info(info)


def test_shield_around_awac(dataset, flow_admin):
    env = SwitchingShield(gym.make("crowdsim/SquareCrossing-v0"), flow_admin)
    model = AWAC("MultiInputPolicy", env, dataset=dataset, batch_size=16, seed=0)
    model.learn(3)
    infos = run_episode(env, lambda obs: model.predict(obs, deterministic=True)[0], max_steps=10)
    for info in infos:
        assert_shield_info(info)
    # and the policy-level switch on a batch of observations
    policy = SwitchingPolicy(model, flow_admin)
    episodes = rollout(
        policy,
        case_seeds(3),
        env_kwargs={"scenario": "circle_crossing"},
        on_step=lambda obs, act, alive: {"switched": policy.last_active.copy()},
    )
    assert len(episodes) == 3 and all(e.extras["switched"].dtype == bool for e in episodes)


# ------------------------------------------------------------------------------------ SwitchingPolicy
def test_switching_policy_single_equals_batch(flow_admin):
    env = gym.make(ENV_ID)
    model = PPO("MultiInputPolicy", env, policy_kwargs=dict(TINY_NET), seed=0)
    observations = [env.reset(seed=1000 + i)[0] for i in range(4)]
    batch = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    policy = SwitchingPolicy(model, flow_admin, threshold=float(np.median(flow_admin.score(batch))))
    actions, _ = policy.predict(batch)
    active = policy.last_active.copy()
    assert actions.shape == (4, 2) and active.any() and not active.all()
    for i, obs in enumerate(observations):
        single = SwitchingPolicy(model, flow_admin, threshold=policy.threshold)
        action, _ = single.predict(obs)
        assert action.shape == (2,)
        np.testing.assert_allclose(action, actions[i], atol=1e-6)
    fallback = ORCAPolicy().predict(batch)[0]
    np.testing.assert_allclose(actions[active], fallback[active], atol=1e-6)
    np.testing.assert_allclose(
        actions[~active], model.predict(batch, deterministic=True)[0][~active], atol=1e-6
    )


def counting_rows(policy: SwitchingPolicy) -> list[int]:
    """The sizes of the batches the policy's direct model is asked about, call by call."""
    sizes, ask = [], policy._direct.predict
    policy._direct.predict = lambda view, *args: sizes.append(len(view["robot"])) or ask(view, *args)
    return sizes


def test_switching_policy_asks_a_feed_forward_model_only_about_the_rows_it_drives():
    env = gym.make(ENV_ID)
    observations = [env.reset(seed=1000 + i)[0] for i in range(150)]
    batch = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    model = AWAC("MultiInputPolicy", env, seed=0)  # the paper's relational-graph actor
    for rate, asked in ((0.3, None), (0.9, 64)):  # 64: the padded floor, above the ~15 rows needed
        policy = SwitchingPolicy(model, RandomSwitch(rate, seed=2))
        sizes = counting_rows(policy)
        actions, _ = policy.predict(batch)
        learned = ~policy.last_active
        assert sizes == [asked or int(learned.sum())]
        np.testing.assert_array_equal(  # to the bit: the network ran a full batch's code paths
            actions[learned], model.predict(batch, deterministic=True)[0][learned]
        )
        np.testing.assert_array_equal(actions[~learned], ORCAPolicy().predict(batch)[0][~learned])
    stochastic = SwitchingPolicy(model, RandomSwitch(0.9, seed=2))
    sizes = counting_rows(stochastic)
    stochastic.predict(batch, deterministic=False)
    assert sizes == [150]  # a sampled action would draw other noise for a smaller batch


def test_switching_policy_resets_rows_on_episode_start():
    admin = ScriptedAdmin([1.0, 0.0, 0.0], min_dwell=5)
    policy = SwitchingPolicy(ORCAPolicy(), admin)
    env = gym.make(ENV_ID)
    obs = {k: np.stack([v, v]) for k, v in env.reset(seed=1000)[0].items()}
    policy.predict(obs)
    np.testing.assert_array_equal(policy.last_active, [True, True])
    policy.predict(obs, episode_start=np.array([True, False]))
    np.testing.assert_array_equal(policy.last_active, [False, True])  # the reset row left, the other dwells


def test_switching_policy_failsafe_rows():
    policy = SwitchingPolicy(ORCAPolicy(), ScriptedAdmin([0.0]))
    env = gym.make(ENV_ID)
    obs = {k: np.stack([v, v]) for k, v in env.reset(seed=1000)[0].items()}
    obs["robot"][1, 0] = np.nan
    actions, _ = policy.predict(obs)
    np.testing.assert_array_equal(policy.last_active, [False, True])
    np.testing.assert_array_equal(policy.last_failsafe, [False, True])
    assert np.isfinite(actions).all()


def test_switching_policy_with_evaluate_policy(flow_admin):
    env = DummyVecEnv([lambda: Monitor(gym.make(ENV_ID)) for _ in range(2)])
    model = PPO("MultiInputPolicy", env, policy_kwargs=dict(TINY_NET), seed=0)
    policy = SwitchingPolicy(model, flow_admin)
    mean, std = evaluate_policy(policy, env, n_eval_episodes=2)
    assert np.isfinite(mean) and np.isfinite(std)


class RowCounting:
    """A feed-forward stand-in model (ORCA's actions) that records the batch sizes it is asked about."""

    def __init__(self):
        self.orca, self.sizes = ORCAPolicy(), []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.sizes.append(len(observation["robot"]))
        actions, _ = self.orca.predict(observation)
        return 0.8 * actions, state  # not the fallback's actions: a mix-up between rows would show


class WholeBatch:
    """The same policy without ``keep_rows``: the rollout asks it about every row to the end."""

    def __init__(self, policy):
        self.policy = policy

    def predict(self, *args, **kwargs):
        return self.policy.predict(*args, **kwargs)

    def start(self, case_seeds):
        self.policy.start(case_seeds)


def test_rollout_narrows_the_policy_batch_to_running_cases_with_the_same_episodes(monkeypatch):
    import crowdsim.rollout as rollout_module

    monkeypatch.setattr(rollout_module, "MIN_POLICY_ROWS", 6)
    seeds = case_seeds(40)

    def run(narrow: bool):
        model = RowCounting()
        # random switching with a dwell: per-row state that must follow its row when the batch narrows
        policy = SwitchingPolicy(model, RandomSwitch(0.4, seed=3), min_dwell=3)

        def on_step(obs, actions, alive):
            assert len(obs["robot"]) == len(actions) == len(alive) == len(policy.last_active)
            return {"active": policy.last_active.copy(), "score": policy.last_scores.copy()}

        episodes = rollout(policy if narrow else WholeBatch(policy), seeds, batch_size=40, on_step=on_step)
        return episodes, model.sizes

    narrowed, sizes = run(True)
    whole, whole_sizes = run(False)
    assert (
        set(whole_sizes) == {40} and min(sizes) < 40 and min(sizes) >= 6
    )  # it narrowed, to the floor at most
    assert sizes == sorted(sizes, reverse=True)
    for a, b in zip(narrowed, whole, strict=True):
        assert (a.case_seed, a.outcome, a.time) == (b.case_seed, b.outcome, b.time)
        np.testing.assert_array_equal(a.robot, b.robot)
        np.testing.assert_array_equal(a.humans, b.humans)
        for key in ("active", "score"):
            np.testing.assert_array_equal(a.extras[key], b.extras[key])


def test_random_switch_keeps_the_whole_batch_draws_when_narrowed():
    def obs(n):
        return {"humans": np.zeros((n, 5, 7)), "mask": np.ones((n, 5))}

    whole, narrowed = RandomSwitch(0.5, seed=7), RandomSwitch(0.5, seed=7)
    first = narrowed.score(obs(10))
    np.testing.assert_array_equal(first, whole.score(obs(10)))
    narrowed.keep_rows(np.array([1, 4, 5, 9]))
    np.testing.assert_array_equal(narrowed.score(obs(4)), whole.score(obs(10))[[1, 4, 5, 9]])
    narrowed.keep_rows(np.array([0, 3]))  # indices into the narrowed rows: cases 1 and 9
    np.testing.assert_array_equal(narrowed.score(obs(2)), whole.score(obs(10))[[1, 9]])
    narrowed.start(range(3))  # a new batch: one draw per row again, the stream goes on
    np.testing.assert_array_equal(narrowed.score(obs(3)), whole.score(obs(3)))


def test_switch_keep_carries_each_rows_state():
    switch = HysteresisSwitch(0.5, 0.2, min_dwell=3, batch_size=4)
    switch.update(np.array([1.0, 0.0, 1.0, 0.0]))
    switch.update(np.array([0.0, 1.0, 0.0, 0.0]))
    held, switches = switch.held.copy(), switch.switches.copy()
    switch.keep(np.array([0, 1]))
    np.testing.assert_array_equal(switch.held, held[:2])
    np.testing.assert_array_equal(switch.switches, switches[:2])
    # row 0 has driven on the fallback for 2 steps of its dwell of 3: a low score does not free it yet
    np.testing.assert_array_equal(switch.update(np.array([0.0, 0.0])), [True, True])


# --------------------------------------------------------------------------------------- RandomSwitch
def test_random_switch_rate_and_seed():
    obs = {"humans": np.zeros((20000, 5, 7)), "mask": np.ones((20000, 5))}
    scores = RandomSwitch(0.3, seed=1).score(obs)
    assert abs(np.mean(scores > RandomSwitch.threshold) - 0.3) < 0.015
    np.testing.assert_array_equal(scores, RandomSwitch(0.3, seed=1).score(obs))
    assert not np.array_equal(scores, RandomSwitch(0.3, seed=2).score(obs))
    assert RandomSwitch(0.0, seed=0).score(obs).max() == 0 and RandomSwitch(1.0, seed=0).score(obs).min() == 1
    single = RandomSwitch(0.5, seed=0).score({"humans": np.zeros((5, 7)), "mask": np.ones(5)})
    assert isinstance(single, float)
    with pytest.raises(ValueError):
        RandomSwitch(1.5)


@pytest.mark.parametrize("rate", [0.0, 1.0])
def test_random_switching_at_rate_0_or_1_runs_once_and_equals_every_seed_run(monkeypatch, rate):
    import sb3_crowdswitch.evaluation as evaluation

    seeds, runs = case_seeds(12), []
    run_method = evaluation.run_method

    def counting(*args, **kwargs):
        runs.append(1)
        return run_method(*args, **kwargs)

    monkeypatch.setattr(evaluation, "run_method", counting)
    reference = rollout(RowCounting(), seeds, batch_size=12)
    args = (RowCounting(), rate, 4, seeds, {}, reference, 12)
    shortcut = evaluation.random_switching(*args)
    assert len(runs) == 1 and RandomSwitch(rate).constant and not RandomSwitch(0.5).constant
    monkeypatch.setattr(RandomSwitch, "constant", property(lambda self: False))
    every_seed = evaluation.random_switching(*args)
    assert len(runs) == 5
    assert shortcut[:2] == every_seed[:2]  # the same floats, averaged over the same 4 entries
    assert [e.time for e in shortcut[2]] == [e.time for e in every_seed[2]]


def test_random_switch_in_the_shield():
    shield = SwitchingShield(gym.make(ENV_ID), RandomSwitch(0.6, seed=0))
    active = []
    for seed in range(1000, 1006):
        infos = run_episode(
            shield, lambda obs: np.array([0.0, 0.0], dtype=np.float32), seed=seed, max_steps=40
        )
        active += [i["shield"]["active"] for i in infos[1:]]
    assert abs(np.mean(active) - 0.6) < 0.1


def test_switching_policy_hides_keys_the_model_never_saw():
    from stable_baselines3 import PPO

    from crowdsim.rollout import case_seeds, rollout
    from sb3_crowdswitch import RandomSwitch, SwitchingPolicy

    model = PPO("MultiInputPolicy", gym.make("crowdsim/CircleCrossing-v0"), n_steps=8, batch_size=8, seed=0)
    policy = SwitchingPolicy(model, RandomSwitch(0.5, seed=0))
    episodes = rollout(policy, case_seeds(3), env_kwargs={"scenario": "pillar_crossing"})
    assert len(episodes) == 3


# ------------------------------------------------------------------------------- actions as the env takes
MALFORMED_ACTIONS = [
    0.5,  # a scalar: no broadcasting to (0.5, 0.5)
    [True, False],
    np.array(["1", "0"]),
    np.zeros((2, 1)),
    np.zeros(3),
    np.array([1.0, 0.0], dtype=object),
    None,
    [[1.0, 0.0]],
]


def _error_of(fn):
    try:
        fn()
    except (TypeError, ValueError) as err:
        return type(err), str(err)
    return None


@pytest.mark.parametrize("score", [0.0, 1.0], ids=["learned drives", "fallback drives"])
@pytest.mark.parametrize("action", MALFORMED_ACTIONS, ids=repr)
def test_shield_refuses_what_the_env_refuses_whoever_drives(action, score):
    bare = gym.make(ENV_ID)
    bare.reset(seed=1000)
    expected = _error_of(lambda: bare.step(action))
    assert expected is not None
    shield = SwitchingShield(gym.make(ENV_ID), ScriptedAdmin([score]))
    obs, _ = shield.reset(seed=1000)
    assert _error_of(lambda: shield.step(action)) == expected
    assert _error_of(lambda: shield.action(action)) == expected
    # nothing ran: the next valid step starts from the reset state
    np.testing.assert_array_equal(shield.last_observation["robot"], obs["robot"])


def test_shield_keeps_the_direction_of_a_long_action_as_the_env_does():
    bare = gym.make(ENV_ID)
    bare.reset(seed=1000)
    bare_obs = bare.step(np.array([3.0, 1.0]))[0]
    shield = SwitchingShield(gym.make(ENV_ID), ScriptedAdmin([0.0]))
    shield.reset(seed=1000)
    obs, _, _, _, info = shield.step(np.array([3.0, 1.0]))
    executed = info["shield"]["executed_action"]
    np.testing.assert_allclose(executed, np.array([3.0, 1.0]) / np.sqrt(10.0), atol=1e-7)  # (0.95, 0.32)
    assert shield.action_space.contains(executed)
    np.testing.assert_allclose(obs["robot"], bare_obs["robot"], atol=1e-6)
    inside = shield.action(np.array([0.3, -0.4], dtype=np.float32))
    np.testing.assert_array_equal(inside, np.array([0.3, -0.4], dtype=np.float32))  # valid: unchanged


def test_switching_policy_checks_the_models_actions_as_the_env_does():
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=1000)

    class Model:
        def __init__(self, action):
            self.action = action

        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            return self.action, state

    for action in MALFORMED_ACTIONS:
        bare = gym.make(ENV_ID)
        bare.reset(seed=1000)
        expected = _error_of(lambda a=action, env=bare: env.step(a))
        policy = SwitchingPolicy(Model(action), ScriptedAdmin([0.0]))
        assert _error_of(lambda p=policy: p.predict(obs)) == expected, action
    policy = SwitchingPolicy(Model(np.array([np.inf, 0.0])), ScriptedAdmin([0.0]))
    action, _ = policy.predict(obs)  # well formed but not finite: the fallback drives (fail safe)
    assert policy.last_failsafe[0] and policy.last_active[0] and np.isfinite(action).all()


# ------------------------------------------------------------------------------------------ crowd sizes
def test_empty_crowd_is_familiar_not_a_permanent_failsafe(flow_admin):
    shield = SwitchingShield(gym.make(ENV_ID, human_num=0), flow_admin)
    infos = run_episode(shield, lambda obs: np.array([1.0, 0.0], dtype=np.float32), max_steps=30)
    assert all(i["shield"]["score"] == flow_admin.empty_score for i in infos)
    assert not any(i["shield"]["failsafe"] or i["shield"]["active"] for i in infos)
    handed_over = SwitchingShield(gym.make(ENV_ID, human_num=0), flow_admin.configure(empty_score=np.inf))
    infos = run_episode(handed_over, lambda obs: np.zeros(2, dtype=np.float32), max_steps=5)
    assert all(i["shield"]["active"] and not i["shield"]["failsafe"] for i in infos)


def test_model_with_more_slots_than_the_crowd_is_padded(flow_admin):
    model = PPO("MultiInputPolicy", gym.make(ENV_ID), policy_kwargs=dict(TINY_NET), seed=0)  # 5 slots
    obs, _ = gym.make(ENV_ID, human_num=3).reset(seed=1000)
    assert obs["humans"].shape == (3, 7)
    policy = SwitchingPolicy(model, flow_admin, threshold=np.inf)
    with warnings_as_errors():
        action, _ = policy.predict(obs)
    assert not policy.last_failsafe[0] and not policy.last_active[0]
    padded = {
        "robot": obs["robot"],
        "humans": np.concatenate([obs["humans"], np.zeros((2, 7), np.float32)]),
        "mask": np.concatenate([obs["mask"], np.zeros(2, np.float32)]),
    }
    np.testing.assert_array_equal(action, model.predict(padded, deterministic=True)[0])


def warnings_as_errors():
    import warnings

    ctx = warnings.catch_warnings()
    ctx.__enter__()
    warnings.simplefilter("error", RuntimeWarning)
    return _Exit(ctx)


class _Exit:
    def __init__(self, ctx):
        self.ctx = ctx

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.ctx.__exit__(*exc)
        return False


def test_empty_batch_gives_no_actions(flow_admin):
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=1000)
    empty = {k: v[None][:0] for k, v in obs.items()}
    model = PPO("MultiInputPolicy", env, policy_kwargs=dict(TINY_NET), seed=0)
    policy = SwitchingPolicy(model, flow_admin)
    actions, state = policy.predict(empty)
    assert actions.shape == (0, 2) and actions.dtype == np.float32 and state is None
    assert policy.last_active.shape == policy.last_scores.shape == (0,)
    assert flow_admin.score(empty).shape == (0,)
    actions, _ = policy.predict({k: np.stack([v, v]) for k, v in obs.items()})  # and it goes on
    assert actions.shape == (2, 2)


# --------------------------------------------------------------------------------- the fast model path
@pytest.mark.parametrize("algo", ["awac", "ppo", "sac"])
def test_direct_policy_gives_model_predict_bit_for_bit(algo):
    from sb3_crowdswitch.shield import direct_policy

    env = gym.make(ENV_ID)
    cls = {"awac": AWAC, "ppo": PPO, "sac": SAC}[algo]
    kwargs = {} if algo == "awac" else dict(policy_kwargs=dict(TINY_NET))
    model = cls("MultiInputPolicy", env, seed=0, **kwargs)
    direct = direct_policy(model)
    assert direct is not None
    observations = [env.reset(seed=1000 + i)[0] for i in range(3)]
    batch = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    for obs, single in [(observations[0], True), (batch, False)]:
        expected, _ = model.predict(obs, deterministic=True)
        got = direct.predict(obs, single, deterministic=True)
        assert got.dtype == expected.dtype
        np.testing.assert_array_equal(got, expected)
    model.policy.set_training_mode(True)  # e.g. left in training mode by learn(): switched back once
    np.testing.assert_array_equal(
        direct.predict(batch, False, True), model.predict(batch, deterministic=True)[0]
    )


def test_direct_awac_trace_follows_the_models_weights():
    # the one-observation trace is frozen with the actor's weights: an optimiser step or a load_state_dict on
    # the model after the policy was built must reach the next decision (never a stale frozen copy)
    from sb3_crowdswitch.shield import direct_policy

    env = gym.make(ENV_ID)
    model = AWAC("MultiInputPolicy", env, seed=0)
    direct = direct_policy(model)
    obs = env.reset(seed=1000)[0]
    first = direct.predict(obs, True, deterministic=True)
    assert direct._traces._frozen  # the decision runs a frozen trace
    with torch.no_grad():
        model.actor.mu.bias.add_(0.3)
    moved = direct.predict(obs, True, deterministic=True)
    assert not np.array_equal(moved, first)
    np.testing.assert_array_equal(moved, model.predict(obs, deterministic=True)[0])
    other = AWAC("MultiInputPolicy", env, seed=1)
    model.policy.load_state_dict(other.policy.state_dict())
    np.testing.assert_array_equal(
        direct.predict(obs, True, deterministic=True), other.predict(obs, deterministic=True)[0]
    )


def test_model_is_not_evaluated_when_the_fallback_drives_every_row(flow_admin):
    env = gym.make(ENV_ID)
    model = PPO("MultiInputPolicy", env, policy_kwargs=dict(TINY_NET), seed=0)
    calls = []
    original = model.policy._predict
    model.policy._predict = lambda *a, **k: calls.append(1) or original(*a, **k)
    obs, _ = env.reset(seed=1000)
    SwitchingPolicy(model, flow_admin, threshold=-np.inf).predict(obs)
    assert calls == []
    action, _ = SwitchingPolicy(model, flow_admin, threshold=np.inf).predict(obs)
    assert calls == [1]
    np.testing.assert_array_equal(action, model.predict(obs, deterministic=True)[0])
