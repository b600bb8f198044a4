"""ClearanceTrigger: the constant-velocity clearance of a proposed action, from the observation only."""

import numpy as np
import pytest

from sb3_crowdswitch.triggers import ClearanceTrigger, ObstacleTrigger, make_triggers, predicted_clearance


def _obs(humans, v_pref=1.0, radius=0.3, obstacles=None):
    """One-row batch: humans as (px, py, vx, vy, radius) tuples in the goal frame."""
    n = max(len(humans), 1)
    rows = np.zeros((1, n, 7), dtype=np.float32)
    mask = np.zeros((1, n), dtype=np.float32)
    for j, (px, py, vx, vy, r) in enumerate(humans):
        rows[0, j] = (px, py, vx, vy, r, np.hypot(px, py), r + radius)
        mask[0, j] = 1
    robot = np.array([[4.0, v_pref, 0.0, radius, 0.0, 0.0]], dtype=np.float32)
    obs = {"robot": robot, "humans": rows, "mask": mask}
    if obstacles is not None:
        obs["obstacles"] = np.asarray([obstacles], dtype=np.float32)
        obs["obstacle_mask"] = np.ones((1, len(obstacles)), dtype=np.float32)
    return obs


def test_head_on_pedestrian_clearance_is_exact():
    # pedestrian 3 m ahead walking towards the robot at 1 m/s, robot at 1 m/s: gap closes at 2 m/s
    obs = _obs([(3.0, 0.0, -1.0, 0.0, 0.3)])
    forward = np.array([[1.0, 0.0]])
    assert predicted_clearance(obs, forward, 0.5)[0] == pytest.approx(3.0 - 1.0 - 0.6, abs=1e-6)
    assert predicted_clearance(obs, forward, 2.0)[0] == pytest.approx(-0.6, abs=1e-6)  # contact at 1.2 s
    assert ClearanceTrigger(horizon=1.0, margin=0.05)(obs, forward).tolist() == [False]
    assert ClearanceTrigger(horizon=1.5, margin=0.05)(obs, forward).tolist() == [True]
    # stepping aside: closest approach at 1.5 s, at (1.5, -1.5) relative to the robot
    side = np.array([[0.0, 1.0]])
    assert predicted_clearance(obs, side, 3.0)[0] == pytest.approx(1.5 * np.sqrt(2) - 0.6, abs=1e-6)
    assert not ClearanceTrigger(horizon=3.0, margin=0.05)(obs, side)[0]


def test_action_norm_is_limited_and_scaled_by_v_pref():
    obs = _obs([(2.0, 0.0, 0.0, 0.0, 0.3)], v_pref=0.5)
    # a (3, 0) action runs at norm 1 -> 0.5 m/s: after 1 s the robot is 1.5 m from the pedestrian
    assert predicted_clearance(obs, np.array([[3.0, 0.0]]), 1.0)[0] == pytest.approx(1.5 - 0.6, abs=1e-6)


def test_padding_far_pedestrians_and_broken_rows():
    obs = _obs([(1.0, 0.0, 0.0, 0.0, 0.3), (0.0, 0.0, 0.0, 0.0, 0.0)])
    obs["mask"][0, 1] = 0  # a padded row on top of the robot is ignored
    stay = np.zeros((1, 2))
    assert predicted_clearance(obs, stay, 1.0)[0] == pytest.approx(0.4, abs=1e-6)
    assert predicted_clearance(obs, stay, 1.0, sensing_radius=0.5)[0] == np.inf
    assert not ClearanceTrigger(1.0, 0.05, sensing_radius=0.5)(obs, stay)[0]
    assert ClearanceTrigger(1.0, 0.05)(obs, np.array([[np.nan, 0.0]]))[0]  # fail safe
    obs["humans"][0, 0, 2] = np.inf
    assert ClearanceTrigger(1.0, 0.05)(obs, stay)[0]


def test_obstacle_edges_on_the_path_trigger():
    wall = [(1.0, -1.0, 1.0, 1.0)]  # a wall 1 m ahead across the path
    obs = _obs([], obstacles=wall)
    forward, back = np.array([[1.0, 0.0]]), np.array([[-1.0, 0.0]])
    assert ClearanceTrigger(1.0, 0.05)(obs, forward)[0]
    assert not ClearanceTrigger(1.0, 0.05)(obs, back)[0]
    assert ObstacleTrigger(4.0)(obs, back).tolist() == [True]
    assert ObstacleTrigger(0.5)(obs, back).tolist() == [False]
    assert ObstacleTrigger(4.0)(_obs([]), back).tolist() == [False]  # no obstacle keys at all


def test_batches_and_bad_arguments():
    obs = _obs([(3.0, 0.0, -1.0, 0.0, 0.3)])
    batch = {k: np.repeat(v, 3, axis=0) for k, v in obs.items()}
    actions = np.array([[1.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])
    assert ClearanceTrigger(1.5, 0.05)(batch, actions).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="actions"):
        predicted_clearance(batch, actions[:2], 1.0)
    for bad in ({"horizon": -1.0}, {"margin": float("nan")}, {"sensing_radius": 0.0}):
        with pytest.raises(ValueError):
            ClearanceTrigger(**bad)
    with pytest.raises(ValueError, match="radius"):
        ObstacleTrigger(-1.0)


def test_make_triggers_from_a_recipe_list():
    clearance, obstacle = make_triggers(
        [{"kind": "clearance", "horizon": 1.0, "margin": 0.15}, {"kind": "obstacle"}]
    )
    assert (clearance.horizon, clearance.margin, obstacle.radius) == (1.0, 0.15, 4.0)
    with pytest.raises(ValueError, match="unknown trigger kind"):
        make_triggers([{"kind": "os.system"}])
    with pytest.raises(ValueError, match="needs a 'kind'"):
        make_triggers([{"horizon": 1.0}])
    with pytest.raises(ValueError, match="clearance"):
        make_triggers([{"kind": "clearance", "speed": 2.0}])
    with pytest.raises(TypeError):
        make_triggers({"kind": "clearance"})


# --- the named rule settings of zoo/hyperparams/flow.yml ------------------------------------------------


class Forward:
    """A stand-in SB3 model: full speed towards the goal in every row."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.tile(np.array([1.0, 0.0], dtype=np.float32), (len(observation["robot"]), 1)), None


def _two_rows():
    """Row 0: a pedestrian 1 m ahead walking at the robot; row 1: one 3 m behind walking away."""
    near, far = _obs([(1.0, 0.0, -0.5, 0.0, 0.3)]), _obs([(-3.0, 0.0, -0.5, 0.0, 0.3)])
    return {key: np.concatenate([near[key], far[key]]) for key in near}


def test_clearance_setting_builds_from_the_recipe():
    from sb3_crowdswitch import switch_setting
    from sb3_crowdswitch.switch_settings import needs_administrator, rule_settings
    from sb3_crowdswitch.triggers import NeverSwitch

    administrator, (clearance, obstacle) = switch_setting("clearance")
    assert isinstance(administrator, NeverSwitch) and administrator.min_dwell == 1
    assert (clearance.horizon, clearance.margin, clearance.sensing_radius, obstacle.radius) == (
        3.0,
        0.2,
        None,
        4.0,
    )
    assert rule_settings()["clearance"]["administrator"] == "none" and not needs_administrator("clearance")
    # a fitted setting is the caller's administrator, without triggers
    fitted = object()
    assert needs_administrator("local_ensemble") and switch_setting("local_ensemble", fitted) == (fitted, [])


def test_switching_policy_with_the_clearance_setting():
    from sb3_crowdswitch import SwitchingPolicy, switch_setting

    administrator, triggers = switch_setting("clearance")
    policy = SwitchingPolicy(Forward(), administrator, triggers=triggers)
    batch = _two_rows()
    actions, _ = policy.predict(batch)
    assert policy.last_active.tolist() == [True, False]  # ORCA drives only where the action closes in
    assert policy.last_triggered.tolist() == [[True, False], [False, False]]
    np.testing.assert_array_equal(actions[1], [1.0, 0.0])


def test_switching_shield_with_the_clearance_setting():
    import gymnasium as gym

    import crowdsim  # noqa: F401  (registers the envs)
    from sb3_crowdswitch import SwitchingShield, switch_setting

    administrator, triggers = switch_setting("clearance")
    env = SwitchingShield(gym.make("crowdsim/CircleCrossing-v0"), administrator, triggers=triggers)
    env.reset(seed=1000)
    seen = []
    for _ in range(40):  # straight through the crossing crowd: the trigger must hand over at some step
        _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        seen.append((bool(info["shield"]["triggered"]), bool(info["shield"]["active"])))
        if terminated or truncated:
            break
    assert any(t for t, _ in seen) and all(active for triggered, active in seen if triggered)
    env.close()


def _recipe_copy(tmp_path, monkeypatch, rules):
    import shutil

    import yaml

    from sb3_crowdswitch.recipes import zoo_dir

    folder = tmp_path / f"zoo{len(list(tmp_path.glob('zoo*')))}"  # a fresh copy per call
    shutil.copytree(zoo_dir(), folder)
    path = folder / "hyperparams" / "flow.yml"
    recipe = yaml.safe_load(path.read_text())
    recipe["crowdsim/SquareCrossing-v0"]["rules"] = rules
    path.write_text(yaml.safe_dump(recipe))
    monkeypatch.setenv("CROWDSWITCH_ZOO", str(folder))


@pytest.mark.parametrize(
    "rule, message",
    [
        ({"triggers": [{"kind": "nope"}]}, "unknown trigger kind"),
        ({"triggers": [{"kind": "clearance", "horizon": -1.0}]}, "horizon must be"),
        ({"triggers": [{"horizon": 1.0}]}, "needs a 'kind'"),
        ({"triggers": {"kind": "obstacle"}}, "must be a list"),
        ({"triggers": []}, "non-empty 'triggers'"),
        ({"administrator": "oracle", "triggers": [{"kind": "obstacle"}]}, "administrator must be 'none'"),
        ({"admin": "none", "triggers": [{"kind": "obstacle"}]}, "unknown key"),
        ({"min_dwell": 0, "triggers": [{"kind": "obstacle"}]}, "min_dwell"),
    ],
)
def test_bad_rule_settings_are_clear_value_errors(tmp_path, monkeypatch, rule, message):
    from sb3_crowdswitch import switch_setting

    _recipe_copy(tmp_path, monkeypatch, {"bad": rule})
    with pytest.raises(ValueError, match=message):
        switch_setting("bad")


def test_unknown_settings_and_missing_administrators(tmp_path, monkeypatch):
    from sb3_crowdswitch import switch_setting

    with pytest.raises(ValueError, match="unknown switch setting 'clearence'.*clearance"):
        switch_setting("clearence")
    with pytest.raises(ValueError, match="needs the fitted administrator"):
        switch_setting("paper")
    with pytest.raises(ValueError, match="uses no administrator"):
        switch_setting("clearance", object())
    with pytest.raises(ValueError, match="no entry"):
        switch_setting("clearance", env_id="crowdsim/Nowhere-v0")
    # a rule on a fitted setting takes that setting's administrator, with its own triggers
    _recipe_copy(
        tmp_path, monkeypatch, {"guarded": {"administrator": "local", "triggers": [{"kind": "obstacle"}]}}
    )
    fitted = object()
    administrator, (obstacle,) = switch_setting("guarded", fitted)
    assert administrator is fitted and obstacle.radius == 4.0
    _recipe_copy(tmp_path, monkeypatch, {"local": {"triggers": [{"kind": "obstacle"}]}})
    with pytest.raises(ValueError, match="both as a setting and as a rule"):
        switch_setting("local")


def test_fitted_setting_hparams_layers_network_overrides_and_setting():
    from sb3_crowdswitch.recipes import load_recipe
    from sb3_crowdswitch.switch_settings import fitted_setting_hparams

    entry = load_recipe("hyperparams/flow.yml")["crowdsim/SquareCrossing-v0"]
    hparams = fitted_setting_hparams("local_ensemble", {"hidden": 8, "false_alarm": 0.5})
    assert hparams["hidden"] == 8  # the override beats the network block
    assert hparams["false_alarm"] == entry["settings"]["local_ensemble"]["false_alarm"]  # the setting wins
    assert hparams["members"] == 3
    assert set(entry["network"]) <= set(hparams)
    with pytest.raises(ValueError, match="no fitted setting 'clearance'"):
        fitted_setting_hparams("clearance")  # a rule fits nothing
