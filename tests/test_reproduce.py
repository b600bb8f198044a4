"""`crowdswitch reproduce`: the quick preset end to end (same code path as the paper preset), and its parts."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from crowdsim.rollout import Episode
from sb3_crowdswitch import plots
from sb3_crowdswitch.evaluation import outcome_changes
from sb3_crowdswitch.recipes import preset
from sb3_crowdswitch.reproduce import Cache, run

METRICS = {"success", "collision", "timeout", "nav_time_mean", "nav_time_std", "path_length", "min_dist"}
METRICS |= {"personal_space_share", "jerk", "switching_rate"}
METHODS = {"ORCA", "Linear", "learning", "proposed (paper)", "proposed (calibrated)", "proposed (local)"}
METHODS |= {
    "proposed (local_ensemble)",
    "proposed (clearance)",
    "random switching (paper rate)",
    "random switching (local_ensemble rate)",
}


def _episode(seed: int, outcome: str) -> Episode:
    zeros = np.zeros((2, 2))
    return Episode(
        seed,
        outcome,
        1.0,
        zeros,
        np.zeros((2, 1, 2)),
        zeros[0],
        zeros[:1],
        np.ones(2),
        0.25,
        np.zeros(1),
        np.zeros(1),
    )


def test_outcome_changes_count_each_case_once():
    reference = [
        _episode(1, "success"),
        _episode(2, "collision"),
        _episode(3, "success"),
        _episode(4, "timeout"),
    ]
    method = [
        _episode(1, "success"),
        _episode(2, "success"),
        _episode(3, "collision"),
        _episode(4, "timeout"),
    ]
    assert outcome_changes(reference, method) == {"S-S": 1, "S-F": 1, "F-S": 1, "F-F": 1}
    with pytest.raises(ValueError, match="missing"):
        outcome_changes(reference[:1], method)


def test_cache_keys_follow_inputs(tmp_path):
    cache = Cache(tmp_path)
    calls = []

    def entry(value):
        return lambda: calls.append(1) or ({"value": value}, [_episode(1000 + value, "success")])

    assert cache.stored("s", Cache.key("a", 1), entry(5))[0] == {"value": 5}
    assert cache.stored("s", Cache.key("a", 1), entry(6))[0] == {"value": 5}
    assert cache.stored("s", Cache.key("a", 2), entry(7))[0] == {"value": 7}
    assert len(calls) == 2
    assert not list(tmp_path.glob("*.pkl"))


def test_cached_episodes_round_trip_without_pickle(tmp_path):
    cache = Cache(tmp_path)
    episode = _episode(1003, "collision")
    episode.extras = {"active": np.array([True, False]), "score": np.array([0.5, np.nan])}
    episode.actions = np.ones((1, 2))
    document, (loaded,) = cache.stored(
        "eval", "k", lambda: ({"rate": float("nan"), "n": np.int64(3)}, [episode])
    )
    assert np.isnan(document["rate"]) and document["n"] == 3
    assert (loaded.case_seed, loaded.outcome, loaded.success) == (1003, "collision", False)
    np.testing.assert_array_equal(loaded.extras["active"], [True, False])
    np.testing.assert_array_equal(loaded.extras["score"], [0.5, np.nan])
    np.testing.assert_array_equal(loaded.actions, np.ones((1, 2)))
    assert loaded.observations is None
    # a damaged entry is refused by name, not half-loaded or recomputed silently
    path = cache.path("eval", "k", ".npz")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="eval-k.npz"):
        cache.episodes("eval", "k", lambda: [episode])


def test_presets_come_from_the_recipe():
    paper, quick = preset("paper"), preset("quick")
    assert paper["n_cases"] == 500 and paper["random_switch_seeds"]["circle_crossing"] == 100
    assert quick["n_cases"] < paper["n_cases"]
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")


def _file_stamps(*roots: Path) -> dict[str, int]:
    """Every file under ``roots`` with its modification time: what a run wrote."""
    return {str(p): p.stat().st_mtime_ns for root in roots for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_quick_preset_end_to_end_and_cached_rerun(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    torch.set_num_threads(2)
    out = tmp_path / "out"
    document = run(out, preset="quick", progress=False)
    results = json.loads((out / "results.json").read_text())
    for scenario in preset("quick")["scenarios"]:
        assert set(results[scenario]) == METHODS
        for metrics in results[scenario].values():
            assert METRICS <= set(metrics)
    assert results["circle_crossing"]["ORCA"]["success"] == 1.0
    assert {"S-S", "S-F", "F-S", "F-F"} == set(
        results["outcome_changes"]["circle_crossing"]["proposed (paper)"]
    )
    tables = (out / "tables.md").read_text()
    for title in ("Table I", "Table II", "Table III", "*(paper)*"):
        assert title in tables
    for name in document["meta"]["figures"]:
        assert (out / name).stat().st_size > 10_000
    assert any("fig8_heatmap" in f for f in document["meta"]["figures"])
    # a rerun finds every stage in the cache: it writes no cache entry or dataset file, and gives
    # the same numbers (checked through files, not wall time, which depends on the machine's load)
    before = _file_stamps(out / "cache", tmp_path / "datasets")
    drawn = {name: (out / name).read_bytes() for name in document["meta"]["figures"]}
    # the rerun draws its figures in this process: the same files as the worker processes drew
    monkeypatch.setattr("sb3_crowdswitch.reproduce.worker_count", lambda requested, jobs: 1)
    run(out, preset="quick", progress=False)
    assert _file_stamps(out / "cache", tmp_path / "datasets") == before
    assert {name: (out / name).read_bytes() for name in drawn} == drawn
    rerun = json.loads((out / "results.json").read_text())  # JSON: NaN metrics became null, comparable
    assert rerun["circle_crossing"] == results["circle_crossing"]


def test_score_histograms_leave_infinite_scores_off_the_axis(tmp_path):
    rng = np.random.default_rng(0)
    scores = {
        "square": rng.normal(0, 1, 200),
        "circle": np.concatenate([rng.normal(2, 1, 150), np.full(50, np.inf)]),
        "pillar": np.full(40, np.inf),  # obstacles always in range: nothing to draw
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NaN densities from an all-infinite scenario
        path = plots.score_histograms(scores, {"threshold": 1.5}, tmp_path / "s.png", "scores")
    assert path.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no finite"):
        plots.score_histograms({"pillar": np.full(3, np.inf)}, {}, tmp_path / "t.png", "scores")


def test_reproduce_runs_one_seed(tmp_path):
    with pytest.raises(ValueError, match="crowdswitch sweep"):
        run(tmp_path, preset="tiny", progress=False)  # refused before any work
    assert not (tmp_path / "cache").exists()


def test_reproduce_options_run_the_perception_and_online_agents_stages(tmp_path, monkeypatch):
    from sb3_crowdswitch import cli, online_agents, perception_study, reproduce

    calls = []
    monkeypatch.setattr(
        reproduce, "run", lambda out, **kw: calls.append(("reproduce", Path(out), kw["preset"]))
    )
    monkeypatch.setattr(
        perception_study, "run", lambda out, preset, reuse, progress: calls.append(("perception", out, reuse))
    )
    monkeypatch.setattr(
        online_agents,
        "run_online_agents",
        lambda out, preset, cache_dir, progress: calls.append(("online", out)),
    )
    out = tmp_path / "out"
    assert cli.main(["reproduce", "--out", str(out), "--preset", "quick", "--no-progress"]) == 0
    assert [c[0] for c in calls] == ["reproduce"]
    calls.clear()
    args = ["reproduce", "--out", str(out), "--preset", "quick", "--with-perception", "--with-online-agents"]
    assert cli.main([*args, "--no-progress"]) == 0
    assert calls == [("reproduce", out, "quick"), ("perception", out / "perception", out), ("online", out)]
