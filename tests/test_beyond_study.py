"""The beyond-the-paper study: trigger-only switching, the validation choice, Table III counts, resumable runs."""

import json

import numpy as np
import pytest

from crowdsim import LinearPolicy
from crowdsim.rollout import rollout
from sb3_crowdswitch.beyond_study import (
    Runs,
    awac_files,
    choose,
    mean_std,
    outcome_changes,
    run_record,
    trigger_rule,
)
from sb3_crowdswitch.evaluation import run_method
from sb3_crowdswitch.triggers import NeverSwitch

SEEDS = [5000, 5001, 5002, 5003]
ENV = {"scenario": "circle_crossing"}


def test_trigger_rule_hands_risky_steps_to_orca_and_never_lowers_success():
    straight = rollout(LinearPolicy(), SEEDS, env_kwargs=ENV)
    guarded = run_method(trigger_rule(LinearPolicy(), 1.0, 0.05, hold=2), SEEDS, ENV)
    flags = np.concatenate([e.extras["active"] for e in guarded])
    assert 0.0 < flags.mean() < 1.0  # the straight line is safe most of the time, not always
    assert sum(e.success for e in guarded) >= sum(e.success for e in straight)
    never = NeverSwitch(3)
    assert never.min_dwell == 3 and never.score({"humans": np.zeros((2, 5, 7))}).tolist() == [-np.inf] * 2
    with pytest.raises(ValueError, match="min_dwell"):
        NeverSwitch(0)


def test_records_table_iii_and_the_validation_choice(tmp_path):
    reference = {"cases": [1, 2, 3], "successes": [True, False, False]}
    record = {"cases": [1, 2, 3], "successes": [False, True, False]}
    assert outcome_changes(reference, record) == {"S-S": 0, "S-F": 1, "F-S": 1, "F-F": 1}
    rows = [
        {
            "rule": "trigger",
            "horizon": h,
            "margin": 0.05,
            "hold": 1,
            "awac": a,
            "success": s,
            "collision": 1 - s,
            "nav_time_mean": t,
            "switching_rate": 0.2,
        }
        for (h, s, t) in ((0.5, 0.985, 8.9), (1.0, 0.992, 9.0), (1.5, 0.996, 9.1))
        for a in (0, 1)
    ]
    chosen = choose(rows, 0.99)
    assert (chosen["horizon"], chosen["reached_target"]) == (1.0, True)  # the fastest one that reaches 99 %
    assert choose(rows, 0.999)["horizon"] == 1.5  # none reaches: the most successful
    # a guard scenario: the 1.0 s horizon loses too much there, so the next fastest that holds is chosen
    guard = [{**r, "success": 0.95 if r["horizon"] == 1.0 else 0.99} for r in rows]
    guarded = choose(rows, 0.99, guard, 0.98)
    assert (guarded["horizon"], guarded["guard_success"]) == (1.5, pytest.approx(0.99))
    with pytest.raises(ValueError, match="no run in the guard scenario"):
        choose(rows, 0.99, guard[:2], 0.98)
    assert awac_files(["a.safetensors", "b.safetensors"]) == {0: "a.safetensors", 1: "b.safetensors"}
    assert awac_files(["0=a", "2=b"]) == {0: "a", 2: "b"}
    with pytest.raises(ValueError, match="distinct seeds"):
        awac_files(["1=a", "1=b"])
    assert mean_std(rows[:2])["success"] == {"mean": pytest.approx(0.985), "std": 0.0, "n": 2}

    runs = Runs(tmp_path)
    calls = []

    def episodes(n):
        calls.append(n)
        return rollout(LinearPolicy(), SEEDS[:n], env_kwargs=ENV)

    first = runs.get("val circle linear", episodes, 2, awac=0)
    again = runs.get("val circle linear", episodes, 2, awac=0)
    assert calls == [2] and json.dumps(first) == json.dumps(again)
    assert first["awac"] == 0 and len(first["successes"]) == 2
    assert [r["cases"] for r in runs.matching("val circle *")] == [SEEDS[:2]] and not runs.matching("test *")
    assert json.loads((tmp_path / "runs" / "val_circle_linear.json").read_text())["cases"] == SEEDS[:2]
    assert run_record(rollout(LinearPolicy(), SEEDS[:1], env_kwargs=ENV), 1.5)["seconds"] == 1.5


def test_the_clearance_setting_is_the_studied_rule(monkeypatch):
    # flow.yml's `clearance`, as the sweep's evaluation task builds it, drives as the study's chosen rule
    from sb3_crowdswitch.sweep import tasks
    from sb3_crowdswitch.sweep.config import Preset

    graph = tasks.build_graph(Preset.load("tiny"))
    params = graph.tasks[graph.evals[0, "circle_crossing", "proposed (clearance)"]].params
    monkeypatch.setattr(tasks, "load_model", lambda cache, key: LinearPolicy())
    swept = run_method(tasks._policy(params, cache=None), SEEDS[:2], ENV)
    studied = run_method(trigger_rule(LinearPolicy(), 3.0, 0.2, hold=1, obstacle_radius=4.0), SEEDS[:2], ENV)
    for a, b in zip(swept, studied, strict=True):
        np.testing.assert_array_equal(a.extras["active"], b.extras["active"])
        np.testing.assert_array_equal(a.robot, b.robot)
        assert a.outcome == b.outcome
    assert np.concatenate([e.extras["active"] for e in swept]).any()  # the rule did hand steps over
