"""Online agents: model files without unpickling (PPO, SAC, TQC), the progress reward, and the study's
bookkeeping (recipes, presets, its plan, monitor traces, the shield check, the table)."""

import argparse
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from stable_baselines3 import PPO, SAC

import crowdsim  # noqa: F401  (registers the envs)
from sb3_crowdswitch import recipes
from sb3_crowdswitch.extractors import RelationalGraphExtractor
from sb3_crowdswitch.online_agents import (
    evaluation_items,
    flow_sources,
    setting_file,
    study_plan,
    study_preset,
)
from sb3_crowdswitch.online_models import is_online_model_file, load_online_model, save_online_model
from sb3_crowdswitch.online_report import render_tables, shield_check, training_row
from sb3_crowdswitch.online_training import Agent, monitor_trace, online_recipe
from sb3_crowdswitch.rewards import ProgressReward
from sb3_crowdswitch.sweep import Storage, build_graph

ENV_ID = "crowdsim/SquareCrossing-v0"
SMALL = dict(
    features_extractor_class=RelationalGraphExtractor,
    features_extractor_kwargs=dict(features_dim=8, x_dim=8, robot_hidden=[8], human_hidden=[8]),
    net_arch=[16],
)


def _observations(n=4):
    vector = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")
    observation, _ = vector.reset(seed=1000)
    vector.close()
    return observation


def _model(algo):  # SB3 writes into policy_kwargs (use_sde): each model gets its own copy
    env = gym.make(ENV_ID)
    if algo == "ppo":
        return PPO("MultiInputPolicy", env, n_steps=16, policy_kwargs=dict(SMALL), seed=0)
    if algo == "sac":
        return SAC("MultiInputPolicy", env, buffer_size=100, policy_kwargs=dict(SMALL), seed=0)
    sb3_contrib = pytest.importorskip("sb3_contrib")
    return sb3_contrib.TQC("MultiInputPolicy", env, buffer_size=100, policy_kwargs=dict(SMALL), seed=0)


@pytest.mark.parametrize("algo", ["ppo", "sac", "tqc"])
def test_model_file_round_trip_gives_the_same_actions(tmp_path, algo):
    model = _model(algo)
    torch.manual_seed(0)
    with torch.no_grad():  # weights away from their initial values, so a mix-up would show
        for parameter in model.policy.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    path = save_online_model(model, tmp_path / algo, env_id=ENV_ID)
    assert path.suffix == ".safetensors" and is_online_model_file(path)
    loaded = load_online_model(path)
    assert type(loaded) is type(model)
    observation = _observations()
    expected, _ = model.predict(observation, deterministic=True)
    actions, _ = loaded.predict(observation, deterministic=True)
    np.testing.assert_array_equal(actions, expected)


def test_ppo_shared_extractor_is_stored_once_and_restored_shared(tmp_path):
    model = _model("ppo")
    path = save_online_model(model, tmp_path / "ppo")
    with safe_open(str(path), framework="pt") as handle:
        names = list(handle.keys())
    assert not any(name.startswith(("pi_features_extractor", "vf_features_extractor")) for name in names)
    loaded = load_online_model(path)
    assert loaded.policy.pi_features_extractor is loaded.policy.features_extractor


def test_damaged_or_foreign_model_files_are_refused_by_name(tmp_path):
    model = _model("sac")
    path = save_online_model(model, tmp_path / "sac")
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # a flipped bit in the last tensor's bytes
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checksum"):
        load_online_model(damaged)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(2)}, str(foreign), metadata={"format": "something/else"})
    with pytest.raises(ValueError, match="format 'something/else'"):
        load_online_model(foreign)
    assert not is_online_model_file(foreign) and not is_online_model_file(tmp_path / "missing")


def test_progress_reward_adds_the_step_progress_and_checks_its_input():
    env = ProgressReward(gym.make(ENV_ID), weight=2.0)
    plain = gym.make(ENV_ID)
    observation, _ = env.reset(seed=1000)
    plain.reset(seed=1000)
    before = observation["robot"][0]
    observation, reward, *_ = env.step(np.array([1.0, 0.0], dtype=np.float32))
    _, plain_reward, *_ = plain.step(np.array([1.0, 0.0], dtype=np.float32))
    assert reward == pytest.approx(plain_reward + 2.0 * (before - observation["robot"][0]))
    assert before - observation["robot"][0] > 0.2  # one 0.25 s step at 1 m/s towards the goal
    with pytest.raises(ValueError, match="weight"):
        ProgressReward(gym.make(ENV_ID), weight=-1.0)
    with pytest.raises(TypeError, match="crowd Dict observation"):
        ProgressReward(gym.make("Pendulum-v1"))


def test_monitor_trace_merges_the_envs_in_time_order(tmp_path):
    header = '#{"t_start": 0.0, "env_id": "x"}\nr,l,t,is_success\n'
    (tmp_path / "0.monitor.csv").write_text(header + "1.0,30,0.5,True\n-0.2,10,2.0,False\n")
    (tmp_path / "1.monitor.csv").write_text(header + "0.5,20,1.0,True\n")
    trace = monitor_trace(tmp_path)
    assert trace["steps"] == [30, 50, 60]
    assert trace["reward"] == [1.0, 0.5, -0.2] and trace["success"] == [1.0, 1.0, 0.0]


def _metrics(success, rate=float("nan")):
    return {
        "success": success,
        "collision": 1 - success,
        "timeout": 0.0,
        "nav_time_mean": 8.0,
        "nav_time_std": 0.5,
        "switching_rate": rate,
    }


def test_shield_check_and_table():
    results = {
        "circle_crossing": {"sac": {"raw": _metrics(0.90), "shield (paper)": _metrics(0.95, 0.2)}},
        "square_crossing": {"sac": {"raw": _metrics(0.98), "shield (paper)": _metrics(0.97, 0.1)}},
    }
    check = shield_check(results)["sac"]["shield (paper)"]
    assert check["circle_delta"] == pytest.approx(0.05) and check["raises_circle"]
    assert check["worst_scenario"] == "square_crossing" and not check["never_lower"]  # 1 point lower
    results["square_crossing"]["sac"]["shield (paper)"] = _metrics(0.976, 0.1)
    assert shield_check(results)["sac"]["shield (paper)"]["never_lower"]  # 0.4 points: within tolerance
    meta = {"n_cases": 500, "case_seeds": "1000..1499", "preset": "paper"}
    reports = {"sac": {"n_timesteps": 20000, "wall_s": 600.0, "episodes": 700, "final_training_success": 0.9}}
    text = render_tables(results, shield_check(results), reports, meta)
    assert "| sac | shield (paper) | +0.050 | 0.950 |" in text
    assert "| sac | 20000 env steps | 600.000 | - | 700 | 0.900 |" in text
    awac = {"gradient_steps": 2500, "train_time_s": 900.0}  # AWAC's training report (offline)
    assert training_row("awac", awac) == "| awac | 2500 gradient steps (offline) | 900.000 | - | - | - |"


def test_study_preset_and_plan_read_every_recipe_and_run_nothing(tmp_path):
    preset, study = study_preset("quick")
    assert preset.seeds == preset.seeds[:1] and preset.flow_settings == tuple(study["shield_settings"])
    assert preset.random_switch_match == ()
    lines = study_plan("quick", Storage.at(tmp_path))
    assert sum("to run  train" in line for line in lines) == len(study["algos"])
    assert any("flow paper seed" in line for line in lines) and any("awac seed" in line for line in lines)
    assert not (tmp_path / "cache").exists()  # a plan computes and writes nothing
    with pytest.raises(ValueError, match="no preset 'nope'"):
        study_preset("nope")
    subset, _ = study_preset("quick", ["paper"], ["square_crossing"])
    assert list(subset.scenarios) == ["square_crossing"] and subset.flow_settings == ("paper",)
    with pytest.raises(ValueError, match="no scenario"):
        study_preset("quick", None, ["corridor_nope"])


def test_online_recipe_refuses_a_bad_entry(tmp_path, monkeypatch):
    shutil.copytree(recipes.zoo_dir(), tmp_path / "zoo")
    monkeypatch.setenv(recipes.ZOO_ENV, str(tmp_path / "zoo"))
    assert online_recipe("sac", ENV_ID)["policy"] == "MultiInputPolicy"
    with pytest.raises(ValueError, match="unknown online algorithm 'dqn'"):
        online_recipe("dqn", ENV_ID)
    with pytest.raises(ValueError, match="no entry for 'crowdsim/Nope-v0'"):
        online_recipe("sac", "crowdsim/Nope-v0")
    path = tmp_path / "zoo" / "hyperparams" / "sac.yml"
    path.write_text(path.read_text().replace("policy: MultiInputPolicy", "policy: MlpPolicy"))
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        online_recipe("sac", ENV_ID)


def test_evaluation_items_use_the_reproductions_tasks_for_awac(tmp_path):
    preset, _ = study_preset("quick")
    graph = build_graph(preset)
    agents = {
        name: Agent(None, f"key-{name}", {}, tmp_path / f"{name}.safetensors") for name in ("sac", "awac")
    }
    sources = flow_sources(graph, Storage.at(tmp_path))
    assert set(sources) == set(graph.settings)
    items = evaluation_items(graph, agents, sources, awac_tasks=True)
    methods = 1 + len(graph.settings)
    assert len(items) == len(preset.scenarios) * len(agents) * methods
    awac = [item for item in items if item.agent == "awac"]
    assert all(item.task is not None and item.task.stage == "eval" for item in awac)
    assert {item.task.params["method"] for item in awac} == {"learning", "proposed"}
    sac = [item for item in items if item.agent == "sac"]
    assert all(item.task is None and item.online for item in sac)
    assert len({item.key for item in sac}) == len(sac)  # one cache entry per scenario and method
    assert [item.flow_file is None for item in sac[:methods]] == [True] + [False] * (methods - 1)
    mixed = evaluation_items(graph, agents, sources, awac_tasks=False)
    assert all(item.task is None and not item.online for item in mixed if item.agent == "awac")
    with pytest.raises(ValueError, match="does not evaluate"):
        flow_sources(graph, Storage.at(tmp_path), {"calibrated": str(tmp_path / "x.pt")})
    with pytest.raises(FileNotFoundError, match="not found"):
        flow_sources(graph, Storage.at(tmp_path), {"paper": str(tmp_path / "x.pt")})
    assert setting_file("paper=a/b=c.pt") == ("paper", "a/b=c.pt")
    with pytest.raises(argparse.ArgumentTypeError, match="SETTING=FILE"):
        setting_file("paper")
