"""Files are input: crafted datasets, model zips and cache entries run no code; damaged files are refused."""

import base64
import json
import os
import pickle
import shutil
import zipfile

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th

from crowdsim import ORCAPolicy
from sb3_crowdswitch import AWAC
from sb3_crowdswitch.cli import main as cli_main
from sb3_crowdswitch.datasets import collect
from sb3_crowdswitch.model_files import load_model, save_model
from sb3_crowdswitch.reproduce import Cache
from sb3_crowdswitch.sweep.storage import EPISODE_ARRAYS
from sb3_crowdswitch.zoo import model_file_loader

SQUARE, CIRCLE = "crowdsim/SquareCrossing-v0", "crowdsim/CircleCrossing-v0"
SMALL = dict(net_arch=[16], features_extractor_kwargs=dict(x_dim=8, features_dim=8))


class Payload:
    """Unpickling this runs ``touch <marker>``: the file-borne code a loader must never run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        th.set_num_threads(1)
        yield {
            env_id: collect(env_id, 1, dataset_id=f"test/{env_id.split('/')[1]}-v0")
            for env_id in (SQUARE, CIRCLE)
        }


def crafted_dataset(dataset, folder, marker, env_id="evil/Evil-v0", keep_spaces=True):
    """A copy of ``dataset`` whose metadata names ``os:system`` as the entry point, with a command."""
    shutil.copytree(dataset.storage.data_path, folder)
    path = folder / "metadata.json"
    metadata = json.loads(path.read_text())
    spec = json.loads(metadata["env_spec"])
    spec.update(id=env_id, entry_point="os:system", kwargs={"command": f"touch {marker}"})
    metadata["env_spec"] = json.dumps(spec)
    if not keep_spaces:  # Minari would make the env just to learn the spaces
        del metadata["observation_space"], metadata["action_space"]
    path.write_text(json.dumps(metadata))
    return folder


def test_the_crafted_dataset_payload_is_live(datasets, tmp_path):
    # control: Minari itself runs the entry point while opening a dataset without stored spaces
    marker = tmp_path / "ran"
    folder = crafted_dataset(datasets[SQUARE], tmp_path / "evil", marker, keep_spaces=False)
    with pytest.raises(Exception):  # noqa: B017,PT011  os.system returns an int, not an env
        minari.MinariDataset(folder)
    assert marker.exists()


@pytest.mark.parametrize(
    ("env_id", "keep_spaces", "message"),
    [
        ("evil/Evil-v0", True, "not one of ours"),
        (SQUARE, True, "points elsewhere"),
        (SQUARE, False, "lacks the serialised"),
    ],
)
def test_a_dataset_entry_point_never_runs(datasets, tmp_path, env_id, keep_spaces, message):
    marker = tmp_path / "ran"
    folder = crafted_dataset(datasets[SQUARE], tmp_path / "evil", marker, env_id, keep_spaces)
    with pytest.raises(ValueError, match=message):
        AWAC("MultiInputPolicy", None, dataset=folder, policy_kwargs=SMALL)
    assert not marker.exists()


def test_the_env_comes_from_our_registry(datasets):
    model = AWAC("MultiInputPolicy", None, dataset=datasets[CIRCLE], policy_kwargs=SMALL)
    assert model.env_id == CIRCLE
    assert model.env.get_attr("spec")[0].entry_point == gym.spec(CIRCLE).entry_point


def test_a_dataset_from_another_env_id_is_an_error_unless_allowed(datasets):
    with pytest.raises(ValueError, match="collected in 'crowdsim/CircleCrossing-v0'.*allow_env_mismatch"):
        AWAC("MultiInputPolicy", gym.make(SQUARE), dataset=datasets[CIRCLE], policy_kwargs=SMALL)
    model = AWAC(
        "MultiInputPolicy",
        gym.make(SQUARE),
        dataset=datasets[CIRCLE],
        policy_kwargs=SMALL,
        allow_env_mismatch=True,
    )
    assert model.replay_buffer.size() == datasets[CIRCLE].total_steps
    with pytest.raises(ValueError, match="allow_env_mismatch"):
        model.load_dataset(datasets[CIRCLE], allow_env_mismatch=False)


def evil_zip(model, tmp_path, marker):
    """An SB3 zip of ``model`` whose ``lr_schedule`` entry is a pickled payload (SB3's own encoding)."""
    model.save(tmp_path / "plain.zip")
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(tmp_path / "plain.zip") as source, zipfile.ZipFile(evil, "w") as target:
        for item in source.infolist():
            content = source.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                data["lr_schedule"] = {
                    ":type:": "<class 'function'>",
                    ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode(),
                }
                content = json.dumps(data).encode()
            target.writestr(item, content)
    return evil


def test_a_pickled_payload_in_a_model_zip_never_runs(datasets, tmp_path):
    model = AWAC("MultiInputPolicy", gym.make(SQUARE), policy_kwargs=SMALL, buffer_size=1)
    marker = tmp_path / "ran"
    evil = evil_zip(model, tmp_path, marker)
    with pytest.raises(ValueError, match="SB3 zip.*--trust-zip"):
        cli_main(["evaluate", "--policy", str(evil), "--cases", "1", "--no-progress"])
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_model(evil)
    with pytest.raises(ValueError, match="--trust-zip"):  # the zoo's enjoy / record_video loader
        model_file_loader().load(evil)
    assert not marker.exists()


def test_a_pickled_cache_entry_is_never_unpickled(tmp_path):
    cache = Cache(tmp_path)
    marker = tmp_path / "ran"
    key = Cache.key("x")
    for suffix in (".pkl", ".npz"):  # the old cache's name, and a pickle under the new name
        cache.path("eval", key, suffix).write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(ValueError, match=f"eval-{key}.npz"):
        cache.episodes("eval", key, list)
    assert not marker.exists()


def test_model_file_round_trip_and_every_byte_flip_refused(tmp_path):
    env = gym.make(SQUARE)
    model = AWAC("MultiInputPolicy", env, policy_kwargs=SMALL, buffer_size=1, seed=0)
    path = save_model(model, tmp_path / "model")
    assert path.name == "model.safetensors"
    loaded = load_model(path)
    obs = {k: v[None] for k, v in env.reset(seed=1000)[0].items()}
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
    assert loaded.env_id == SQUARE
    data = path.read_bytes()
    flipped = tmp_path / "flipped.safetensors"
    positions = np.unique(np.linspace(0, len(data) - 1, 150).astype(int))
    for position in (*range(16), *positions):  # the header's length, its JSON, and the tensors
        damaged = bytearray(data)
        damaged[position] ^= 0xFF
        flipped.write_bytes(bytes(damaged))
        with pytest.raises(ValueError, match="flipped.safetensors"):
            load_model(flipped)


def test_model_files_refuse_non_finite_weights_even_with_a_fresh_checksum(tmp_path):
    model = AWAC("MultiInputPolicy", gym.make(SQUARE), policy_kwargs=SMALL, buffer_size=1)
    with th.no_grad():
        next(model.actor.parameters()).fill_(float("nan"))
    path = save_model(model, tmp_path / "nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        load_model(path)


def _episodes_of_mixed_fields() -> list:
    from crowdsim.rollout import rollout

    episodes = rollout(ORCAPolicy(), [1000, 1001, 1002], env_kwargs={"scenario": "pillar_crossing"})
    episodes[0].extras = {
        "active": np.zeros(len(episodes[0].rewards), bool),
        "score": episodes[0].rewards * 2,
    }
    episodes[1].extras = {"score": episodes[1].rewards.astype(np.float32)}  # another dtype in one field
    episodes[2].actions = np.ones((len(episodes[2].rewards), 2), np.float32)
    return episodes


def _assert_same_episodes(expected: list, actual: list) -> None:
    assert len(expected) == len(actual)
    for a, b in zip(expected, actual, strict=True):
        assert (a.case_seed, a.outcome, a.time, a.dt) == (b.case_seed, b.outcome, b.time, b.dt)
        for name in EPISODE_ARRAYS:
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=True), name
        assert a.extras.keys() == b.extras.keys()
        for name, value in a.extras.items():
            assert value.dtype == b.extras[name].dtype and np.array_equal(value, b.extras[name])
        assert (a.actions is None) == (b.actions is None)
        if a.actions is not None:
            np.testing.assert_array_equal(a.actions, b.actions)


def test_cache_entries_round_trip_in_both_layouts(tmp_path):
    from sb3_crowdswitch.model_files import content_digest
    from sb3_crowdswitch.sweep.storage import load_entry, save_entry

    episodes = _episodes_of_mixed_fields()
    save_entry(tmp_path / "new.npz", {"rate": 0.5}, episodes)
    document, loaded = load_entry(tmp_path / "new.npz")
    assert document == {"rate": 0.5}
    _assert_same_episodes(episodes, loaded)
    # the first layout (one array per episode and field), as earlier versions wrote it, still reads
    arrays, index = {}, []
    for i, e in enumerate(episodes):
        for name in EPISODE_ARRAYS:
            arrays[f"{i}/{name}"] = getattr(e, name)
        arrays.update({f"{i}/extras/{k}": v for k, v in e.extras.items()})
        if e.actions is not None:
            arrays[f"{i}/actions"] = e.actions
        index.append({"case_seed": e.case_seed, "outcome": e.outcome, "time": e.time, "dt": e.dt,
                      "extras": sorted(e.extras), "observations": None, "actions": e.actions is not None})  # fmt: skip
    text = json.dumps({"document": {"rate": 0.5}, "episodes": index})
    arrays["entry"] = np.array(text)
    arrays["sha256"] = np.array(content_digest(text, arrays))
    np.savez(tmp_path / "old.npz", **arrays)
    document, loaded = load_entry(tmp_path / "old.npz")
    assert document == {"rate": 0.5}
    _assert_same_episodes(episodes, loaded)


def test_a_packed_entry_whose_shapes_do_not_add_up_is_refused_by_name(tmp_path):
    from sb3_crowdswitch.model_files import content_digest
    from sb3_crowdswitch.sweep.storage import load_entry, save_entry

    save_entry(tmp_path / "entry.npz", {}, _episodes_of_mixed_fields())
    with np.load(tmp_path / "entry.npz") as data:
        arrays = {name: data[name] for name in data.files}
    shapes = next(name for name in arrays if name.startswith("robot|") and name.endswith("#shapes"))
    arrays[shapes] = arrays[shapes] + 1  # every episode one step longer than its data
    arrays.pop("sha256")
    arrays["sha256"] = np.array(content_digest(str(arrays["entry"]), arrays))  # a consistent checksum
    np.savez(tmp_path / "crafted.npz", **arrays)
    with pytest.raises(ValueError, match="crafted.npz.*robot"):
        load_entry(tmp_path / "crafted.npz")
