"""The AWAC recipe: the command path on a tiny budget, and the paper's learning-based policy (slow)."""

import numpy as np
import pytest
import torch

from crowdsim import ORCAPolicy
from crowdsim.rollout import case_seeds, rollout, summarize
from sb3_crowdswitch.cli import main as cli_main
from sb3_crowdswitch.training import algo_recipe, train


@pytest.fixture(autouse=True)
def local_minari(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    torch.set_num_threads(2)


def test_recipe_is_rl_zoo_schema_keyed_by_env_id():
    recipe = algo_recipe("awac", "crowdsim/SquareCrossing-v0")
    assert recipe["policy"] == "MultiInputPolicy" and recipe["n_timesteps"] > 0
    assert recipe["dataset"]["n_episodes"] == 200
    with pytest.raises(ValueError, match="no entry"):
        algo_recipe("awac", "crowdsim/Corridor-v0")
    with pytest.raises(ValueError, match="unknown algorithm"):
        algo_recipe("ppo", "crowdsim/SquareCrossing-v0")


def test_same_seed_same_training_run(tmp_path):
    obs = rollout(ORCAPolicy(), [1000], env_kwargs={"scenario": "circle_crossing"}, record=True)[
        0
    ].observations
    actions = []
    for _ in range(2):
        model, report = train(n_timesteps=20, seed=3, overrides={"batch_size": 32})
        actions.append(model.predict({k: v[:10] for k, v in obs.items()}, deterministic=True)[0])
    np.testing.assert_array_equal(actions[0], actions[1])
    assert report["gradient_steps"] == 20 and report["dataset_episodes"] == 200


def test_cli_train_and_evaluate(tmp_path, capsys):
    out = tmp_path / "awac.safetensors"
    assert cli_main(["train", "--n-timesteps", "10", "--out", str(out), "--no-progress"]) == 0
    assert out.exists()
    assert cli_main(["evaluate", "--policy", str(out), "--cases", "5", "--no-progress"]) == 0
    assert '"success"' in capsys.readouterr().out
    with pytest.raises(FileNotFoundError, match="neither"):
        cli_main(["evaluate", "--policy", str(tmp_path / "missing.zip")])


def test_cli_loads_an_sb3_zip_only_when_trusted(tmp_path, capsys):
    out = tmp_path / "awac.zip"
    assert cli_main(["train", "--n-timesteps", "2", "--out", str(out), "--no-progress"]) == 0
    with pytest.raises(ValueError, match="unpickles.*--trust-zip"):
        cli_main(["evaluate", "--policy", str(out), "--cases", "2", "--no-progress"])
    with pytest.warns(UserWarning, match="SB3 zip"):
        assert (
            cli_main(["evaluate", "--policy", str(out), "--trust-zip", "--cases", "2", "--no-progress"]) == 0
        )


@pytest.mark.slow
def test_recipe_learns_the_papers_learning_based_policy():
    # Table I: the learning-based policy succeeds >= 90 % in square crossing and is faster than ORCA
    model, _ = train(
        seed=0
    )  # its training time is a benchmark figure (benchmarks/bench_recipe.py), not a test
    seeds = case_seeds(500)
    learned = summarize(rollout(model, seeds, env_kwargs={"scenario": "square_crossing"}))
    orca = summarize(rollout(ORCAPolicy(), seeds, env_kwargs={"scenario": "square_crossing"}))
    assert learned["success"] >= 0.9
    assert learned["nav_time_mean"] < orca["nav_time_mean"]
