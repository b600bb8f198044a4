"""``python -m sb3_crowdswitch.zoo``: rl_zoo3's own train / enjoy / record_video with AWAC, plain and shielded.

One short offline training run (module fixture) through rl_zoo3's ``train()`` in a temporary folder, then enjoy
and record_video on it, with and without the flow shield.
"""

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("rl_zoo3")

from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER  # noqa: E402
from rl_zoo3.utils import ALGOS  # noqa: E402

import crowdsim  # noqa: E402, F401  (registers the envs)
from sb3_crowdswitch import zoo  # noqa: E402
from sb3_crowdswitch.awac import AWAC  # noqa: E402

ENV_ID = "crowdsim/SquareCrossing-v0"
RUN_NAME = "crowdsim-SquareCrossing-v0"  # rl_zoo3's EnvironmentName: "/" -> "-"
RECIPE_DATASET = "crowdswitch/squarecrossing/default-n200-s2000-v0"  # zoo/hyperparams/awac.yml's block
N_STEPS = 8
# small networks and batches keep the gradient steps cheap; everything else is the recipe's
FAST = ["batch_size:64", "policy_kwargs:dict(net_arch=[16])"]
TINY_FLOW = dict(depth=1, hidden=16, heads=2, max_epochs=1, batch_size=256, patience=1)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """Train once through rl_zoo3 in a temporary cwd (logs/) and datasets root; yields the run folder."""
    root = tmp_path_factory.mktemp("zoo")
    threads = torch.get_num_threads()
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root / "datasets"))
        patch.chdir(root)
        torch.set_num_threads(1)
        args = ["train", "--env", ENV_ID, "-n", str(N_STEPS), "--seed", "0", "--eval-freq", "4"]
        assert zoo.main([*args, "--eval-episodes", "1", "-params", *FAST]) == 0
        yield root / "logs" / "awac" / f"{RUN_NAME}_1"
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def flow_file(run_dir):
    """A (barely) fitted FlowAdministrator on the recipe's dataset, saved as --shield-flow expects."""
    from sb3_crowdswitch import FlowAdministrator

    path = run_dir.parents[2] / "flow.pt"
    FlowAdministrator(**TINY_FLOW).fit(minari.load_dataset(RECIPE_DATASET)).save(path)
    return path


def read_yaml(path: Path):
    with path.open() as handle:
        return yaml.load(handle, Loader=yaml.UnsafeLoader)  # rl_zoo3 dumps OrderedDicts


def test_awac_registered_with_an_optuna_search_space():
    optuna = pytest.importorskip("optuna")
    assert ALGOS["awac"] is AWAC
    params = {
        "awac_lambda": 0.3,
        "learning_rate": 1e-4,
        "batch_size_pow": 7,
        "one_minus_gamma": 0.01,
        "tau": 0.01,
    }
    sampled = HYPERPARAMS_SAMPLER["awac"](optuna.trial.FixedTrial(params), 2, 1, {})
    assert sampled == {
        "awac_lambda": 0.3,
        "learning_rate": 1e-4,
        "batch_size": 128,
        "gamma": 0.99,
        "tau": 0.01,
    }
    assert HYPERPARAMS_CONVERTER["awac"](params) == sampled  # what --trial-id reloads


def test_train_writes_rl_zoo_layout_with_the_recipe(run_dir):
    params = run_dir / RUN_NAME
    for name in (f"{RUN_NAME}.zip", "best_model.zip", "evaluations.npz"):
        assert (run_dir / name).is_file(), name
    config = read_yaml(params / "config.yml")
    # the recipe's values, its dataset block resolved to the id the model was built with, -params applied
    assert config["dataset"] == RECIPE_DATASET and config["awac_lambda"] == 0.1
    assert config["batch_size"] == 64 and config["policy"] == "MultiInputPolicy"
    args = read_yaml(params / "args.yml")
    assert args["algo"] == "awac" and Path(args["conf_file"]).parts[-3:] == ("zoo", "hyperparams", "awac.yml")
    assert "sb3_crowdswitch" in (params / "command.txt").read_text()
    assert RECIPE_DATASET in minari.list_local_datasets()
    model = AWAC.load(run_dir / f"{RUN_NAME}.zip")
    assert model.num_timesteps == N_STEPS and model.dataset_ref == RECIPE_DATASET  # gradient steps
    assert np.load(run_dir / "evaluations.npz")["timesteps"].tolist() == [4, 8]


def test_enjoy_plain(run_dir, capsys):
    assert zoo.main(["enjoy", "--env", ENV_ID, "--exp-id", "1", "--no-render", "-n", "20"]) == 0
    out = capsys.readouterr().out
    assert f"{RUN_NAME}_1/{RUN_NAME}.zip" in out and "Shield:" not in out


def test_enjoy_shielded(run_dir, flow_file, capsys):
    from sb3_crowdswitch import FlowAdministrator

    base = [
        "enjoy",
        "--env",
        ENV_ID,
        "--exp-id",
        "1",
        "--no-render",
        "-n",
        "20",
        "--shield-flow",
        str(flow_file),
    ]
    # a threshold below every score: the fallback (ORCA) drives every step
    assert zoo.main([*base, "--shield-threshold=-1e9"]) == 0
    assert "Shield: the fallback drove 20/20 steps" in capsys.readouterr().out
    # the administrator's own threshold by default
    assert zoo.main(base) == 0
    threshold = FlowAdministrator.load(flow_file).threshold
    assert f"threshold {threshold:.4g}" in capsys.readouterr().out


def test_enjoy_with_the_clearance_setting(run_dir, capsys):
    # a rule setting: no administrator file, the triggers alone hand steps to ORCA
    base = ["enjoy", "--env", ENV_ID, "--exp-id", "1", "--no-render", "-n", "20"]
    assert zoo.main([*base, "--shield-setting", "clearance"]) == 0
    assert "Shield: the fallback drove" in capsys.readouterr().out


def test_shield_setting_option(tmp_path, flow_file):
    rest = ["--env", ENV_ID, "-n", "5"]
    assert zoo.split_shield_options(["--shield-setting", "clearance", *rest]) == (
        {"setting": "clearance"},
        False,
        rest,
    )
    # a fitted setting takes its administrator file as --shield-flow
    shield, _, _ = zoo.split_shield_options(["--shield-setting", "paper", "--shield-flow", str(flow_file)])
    assert shield == {"setting": "paper", "flow": str(flow_file.resolve())}
    with pytest.raises(ValueError, match="unknown switch setting 'nope'"):
        zoo.split_shield_options(["--shield-setting", "nope", *rest])
    with pytest.raises(ValueError, match="takes no --shield-flow"):
        zoo.split_shield_options(["--shield-setting", "clearance", "--shield-flow", str(flow_file)])
    with pytest.raises(ValueError, match="needs its fitted administrator"):
        zoo.split_shield_options(["--shield-setting", "local"])
    with pytest.raises(ValueError, match="flow= .* or setting="):
        zoo.flow_shield(gym.make(ENV_ID))


def test_flow_shield_takes_a_named_setting():
    from sb3_crowdswitch.triggers import NeverSwitch

    env = zoo.flow_shield(gym.make("crowdsim/CircleCrossing-v0"), setting="clearance", verbose=0)
    shield = env.env  # ShieldLog(SwitchingShield(env))
    assert isinstance(shield.administrator, NeverSwitch) and shield.triggers.names
    env.reset(seed=1000)
    fired = []
    for _ in range(40):  # straight through the crossing crowd
        _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        fired.append(bool(info["shield"]["triggered"]))
        if terminated or truncated:
            break
    assert any(fired)
    env.close()


def test_record_video_plain_and_shielded(run_dir, flow_file):
    base = ["record_video", "--env", ENV_ID, "--exp-id", "1", "-n", "6"]
    assert zoo.main(base) == 0
    assert zoo.main([*base, "--shield-flow", str(flow_file), "--shield-threshold=-1e9"]) == 0
    for folder in ("videos", "videos-shielded"):  # a shielded clip does not overwrite the plain one
        clips = list((run_dir / folder).glob("*.mp4"))
        assert len(clips) == 1 and clips[0].stat().st_size > 0, folder


def test_continue_training_uses_the_conf_dataset_and_one_env(run_dir):
    small = "dataset:dict(n_episodes=5)"
    args = ["train", "--env", ENV_ID, "-n", "3", "--eval-freq", "-1", "-i", str(run_dir / f"{RUN_NAME}.zip")]
    with pytest.warns(UserWarning, match="n_envs=2 ignored"):
        assert zoo.main([*args, "-params", *FAST, "n_envs:2", small]) == 0
    runs = sorted(run_dir.parent.glob(f"{RUN_NAME}_*"), key=lambda p: int(p.name.rsplit("_", 1)[1]))
    model = AWAC.load(runs[-1] / f"{RUN_NAME}.zip")
    assert model.dataset_ref == "crowdswitch/squarecrossing/default-n5-s2000-v0" and model.n_envs == 1


def test_offline_training_refuses_normalize_and_needs_a_dataset(run_dir):
    args = ["train", "--env", ENV_ID, "-n", "2", "--eval-freq", "-1", "-params"]
    with pytest.raises(ValueError, match="normalize is not supported"):
        zoo.main([*args, "normalize:True"])
    with pytest.raises(ValueError, match="needs a dataset"):
        zoo.main([*args, "dataset:None"])


def test_flow_shield_is_an_rl_zoo_env_wrapper(flow_file, capsys):
    env = zoo.flow_shield(
        gym.make(ENV_ID), str(flow_file), threshold=-1e9, fallback="crowdsim.policies.LinearPolicy"
    )
    env.reset(seed=1000)
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["shield"]["active"] and info["shield"]["threshold"] == -1e9
    assert np.linalg.norm(info["shield"]["executed_action"]) > 0.5  # the straight-line fallback drove
    assert env.summary()["fallback_steps"] == 1
    env.close()
    assert "the fallback drove 1/1 steps" in capsys.readouterr().out


def test_command_line_errors(tmp_path, capsys):
    assert zoo.main([]) == 2 and zoo.main(["--help"]) == 0
    assert "train,enjoy,record_video" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        zoo.main(["enjoy", "--shield-threshold", "1.0"])  # without --shield-flow
    with pytest.raises(FileNotFoundError, match="no administrator file"):
        zoo.main(["enjoy", "--shield-flow", str(tmp_path / "missing.pt")])


def test_python_m_entry_point_shielded(run_dir, flow_file):
    # the real command line: the shield wrapper is imported by dotted path while zoo.py runs as __main__
    command = [sys.executable, "-m", "sb3_crowdswitch.zoo", "enjoy", "--env", ENV_ID, "--exp-id", "1"]
    command += ["--no-render", "-n", "5", "--num-threads", "1", "--shield-flow", str(flow_file)]
    env = {**os.environ, "MINARI_DATASETS_PATH": str(run_dir.parents[2] / "datasets")}
    done = subprocess.run(
        command, cwd=run_dir.parents[2], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Shield: the fallback drove" in done.stdout


# ------------------------------------------------------------------------ online recipes (PPO, SAC, TQC)
# a few hundred steps with small batches: enough to exercise the recipe end to end, not to learn
ONLINE_FAST = {
    "sac": ["learning_starts:100", "batch_size:32", "gradient_steps:1"],
    "ppo": ["n_envs:2", "n_steps:64", "batch_size:64", "n_epochs:1"],
}


def test_rl_zoo3_command_line_trains_the_sac_recipe_and_the_model_is_shielded(tmp_path, flow_file):
    """The command of docs/agents.md, as written, then the saved model behind SwitchingPolicy."""
    from stable_baselines3 import SAC

    from sb3_crowdswitch import FlowAdministrator, SwitchingPolicy
    from sb3_crowdswitch.recipes import zoo_dir

    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", ENV_ID]
    command += ["--gym-packages", "crowdsim", "-conf", str(zoo_dir() / "hyperparams" / "sac.yml")]
    command += ["-n", "300", "--seed", "0", "--eval-freq", "-1", "--num-threads", "1", "-f", "logs"]
    command += ["-params", *ONLINE_FAST["sac"]]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    run = tmp_path / "logs" / "sac" / f"{RUN_NAME}_1"
    config = read_yaml(run / RUN_NAME / "config.yml")
    assert config["policy"] == "MultiInputPolicy" and "RelationalGraphExtractor" in config["policy_kwargs"]
    monitor = (run / "0.monitor.csv").read_text().splitlines()
    assert monitor[1].split(",")[-1] == "is_success"  # success is traced per episode

    model = SAC.load(run / f"{RUN_NAME}.zip", device="cpu")  # made by this test: trusted
    assert type(model.policy.actor.features_extractor).__name__ == "RelationalGraphExtractor"
    policy = SwitchingPolicy(model, FlowAdministrator.load(flow_file))
    vector = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    observation, _ = vector.reset(seed=1000)
    actions, _ = policy.predict(observation, deterministic=True)
    assert actions.shape == (3, 2) and np.isfinite(actions).all() and policy.last_active.shape == (3,)
    vector.close()


def test_zoo_entry_trains_ppo_with_a_model_file_then_enjoys_and_records_it_shielded(
    tmp_path, flow_file, capsys, monkeypatch
):
    from sb3_crowdswitch.online_models import load_online_model

    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    args = ["train", "--algo", "ppo", "--env", ENV_ID, "-n", "256", "--seed", "0", "--eval-freq", "-1"]
    try:
        assert zoo.main([*args, "--num-threads", "1", "-params", *ONLINE_FAST["ppo"]]) == 0
    finally:
        torch.set_num_threads(threads)
    run = tmp_path / "logs" / "ppo" / f"{RUN_NAME}_1"
    assert (
        Path(read_yaml(run / RUN_NAME / "args.yml")["conf_file"]).name == "ppo.yml"
    )  # our recipe by default
    model = load_online_model(run / f"{RUN_NAME}.safetensors")
    assert model.n_envs == 1 and model.num_timesteps >= 256
    capsys.readouterr()
    base = ["--algo", "ppo", "--env", ENV_ID, "--exp-id", "1", "-n", "20", "--shield-flow", str(flow_file)]
    assert zoo.main(["enjoy", *base, "--no-render", "--shield-threshold=-1e9"]) == 0
    out = capsys.readouterr().out
    assert "model file, no unpickling" in out and "Shield: the fallback drove 20/20 steps" in out
    assert zoo.main(["record_video", *base]) == 0
    clips = list((run / "videos-shielded").glob("*.mp4"))
    assert len(clips) == 1 and clips[0].stat().st_size > 0


def test_online_zip_without_a_model_file_needs_trust(tmp_path):
    loader = zoo.model_file_loader(trust_zip=False, algo="sac")
    with pytest.raises(ValueError, match="explicit trust option"):
        loader.load(tmp_path / "missing.zip")
    with pytest.raises(ValueError, match="no model file format"):
        zoo.model_file_loader(algo="dqn")
