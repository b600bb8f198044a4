"""Sweeps: the typed preset and method record, cache keys from the whole configuration, the local and Ray
executors giving identical results, and a failed sweep resuming with only what was missing."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file

from sb3_crowdswitch import cli
from sb3_crowdswitch.sweep import Method, Preset, Storage, TaskFailed, build_graph, execute, run_sweep
from sb3_crowdswitch.sweep import tasks as sweep_tasks
from sb3_crowdswitch.sweep.executors import RAY_MISSING, make_executor

HAS_RAY = importlib.util.find_spec("ray") is not None
NO_RAY = (
    "Ray is not installed (pip install 'sb3-crowdswitch[ray]'; scripts/setup.sh installs it where it can)"
)


@pytest.fixture
def tiny() -> Preset:
    return Preset.load("tiny")


def test_presets_are_typed_and_own_their_seeds(tiny):
    paper = Preset.load("paper")
    assert paper.seeds == (0,) and paper.n_cases == 500 and "circle_crossing" in paper.scenarios
    assert tiny.seeds == (0, 1) and Preset.load("tiny", [3, 4, 5]).seeds == (3, 4, 5)
    assert tiny.with_seeds([7]).seeds == (7,)
    assert tiny.orca_options()["time_horizon"] == 5.0  # the full ORCA configuration, defaults included
    with pytest.raises(ValueError, match="repeat"):
        tiny.with_seeds([1, 1])
    with pytest.raises(ValueError, match="orca has unknown option"):
        dataclasses.replace(tiny, orca={"horizon": 3})
    with pytest.raises(ValueError, match="unknown preset"):
        Preset.load("huge")


def test_method_record_names():
    assert Method("proposed", "paper").name == "proposed (paper)"
    assert Method("random", "local").name == "random switching (local rate)"
    assert not Method("orca").per_seed and Method("learning").per_seed
    with pytest.raises(ValueError, match="unknown method kind"):
        Method("oracle")
    with pytest.raises(ValueError, match="setting"):
        Method("proposed")


def test_graph_dependencies_and_shared_rule_based_tasks(tiny):
    graph = build_graph(tiny)
    # what needs nothing: the dataset and the rule-based methods' evaluations (ORCA, straight line)
    assert [t.stage for t in graph.tasks.values() if not t.deps] == [
        "dataset",
        "eval",
        "eval",
        "eval",
        "eval",
    ]
    position = {key: i for i, key in enumerate(graph.tasks)}
    for key, task in graph.tasks.items():  # topological: every dependency comes first
        assert all(position[d] < position[key] for d in task.deps)
    # 1 dataset, 2 AWAC, 2 x 2 flows, per scenario 2 rule-based + 2 seeds x (learning, 2 proposed, the
    # clearance rule, random)
    assert len(graph.tasks) == 1 + 2 + 4 + 2 * (2 + 2 * 5)
    rule = graph.tasks[graph.evals[0, "circle_crossing", "proposed (clearance)"]]
    assert rule.deps == (graph.awac[0],) and rule.params["rule"]["administrator"] == "none"
    assert graph.evals[0, "circle_crossing", "ORCA"] == graph.evals[1, "circle_crossing", "ORCA"]
    assert graph.evals[0, "circle_crossing", "learning"] != graph.evals[1, "circle_crossing", "learning"]


def test_settings_with_the_same_fit_share_it(tiny):
    graph = build_graph(dataclasses.replace(tiny, flow_settings=("paper", "calibrated", "local")))
    paper, calibrated, local = (graph.tasks[graph.flows[0, s]] for s in ("paper", "calibrated", "local"))
    # calibrated differs from paper only in its decision options: it re-thresholds paper's fit on one thread
    assert calibrated.deps == (paper.key,) and calibrated.threads == 1
    assert calibrated.params["source_file"] == paper.outputs[0]
    assert "source" not in local.params and local.deps == paper.deps  # local fits another graph
    assert graph.tasks[graph.flows[1, "calibrated"]].deps == (graph.flows[1, "paper"],)


def _keys(preset: Preset) -> dict:
    graph = build_graph(preset)
    return {**graph.evals, **{("awac", s): k for s, k in graph.awac.items()}}


def test_cache_keys_follow_the_whole_configuration(tiny, monkeypatch):
    base = _keys(tiny)
    cell = (0, "circle_crossing")
    # an ORCA setting reaches the ORCA method and every switching method's fallback, nothing else
    orca = _keys(dataclasses.replace(tiny, orca={"safety_space": 0.05}))
    for method in ("ORCA", "proposed (paper)", "random switching (paper rate)"):
        assert orca[(*cell, method)] != base[(*cell, method)], method
    for method in ("Linear", "learning"):
        assert orca[(*cell, method)] == base[(*cell, method)], method
    # an administrator setting reaches the switching methods, not the learned policy alone
    flow = _keys(dataclasses.replace(tiny, flow_overrides={**tiny.flow_overrides, "hidden": 8}))
    assert flow[(*cell, "proposed (local)")] != base[(*cell, "proposed (local)")]
    assert flow[(*cell, "learning")] == base[(*cell, "learning")]
    assert _keys(dataclasses.replace(tiny, n_cases=5))[(*cell, "Linear")] != base[(*cell, "Linear")]
    threads = _keys(dataclasses.replace(tiny, train_threads=2))  # a fit's numbers depend on its threads
    assert threads["awac", 0] != base["awac", 0] and threads[(*cell, "ORCA")] == base[(*cell, "ORCA")]
    # a stage's code version: changed evaluation code invalidates evaluations only
    real = sweep_tasks.code_version
    monkeypatch.setattr(
        sweep_tasks, "code_version", lambda stage: real(stage) + ("x" if stage == "eval" else "")
    )
    code = _keys(tiny)
    assert code[(*cell, "ORCA")] != base[(*cell, "ORCA")] and code["awac", 0] == base["awac", 0]


def test_rule_settings_are_evaluated_without_moving_other_keys(tiny, monkeypatch):
    with_rules, without = build_graph(tiny), build_graph(dataclasses.replace(tiny, rule_settings=()))
    assert without.rules == {} and list(with_rules.rules) == ["clearance"]
    rule_evals = {k for k, t in with_rules.tasks.items() if "rule" in t.params}
    assert len(rule_evals) == 2 * 2  # seeds x scenarios, and nothing fitted for them
    assert {k: t.label for k, t in with_rules.tasks.items() if k not in rule_evals} == {
        k: t.label for k, t in without.tasks.items()
    }
    assert [m.name for m in with_rules.methods][-2:] == [
        "proposed (clearance)",
        "random switching (paper rate)",
    ]
    cell = (0, "circle_crossing", "proposed (clearance)")
    # the rule's own code and its options reach its evaluations, not the others
    real = sweep_tasks.code_version
    monkeypatch.setattr(
        sweep_tasks, "code_version", lambda stage: real(stage) + ("x" if stage == "rule" else "")
    )
    changed = build_graph(tiny)
    assert changed.evals[cell] != with_rules.evals[cell]
    assert {k: v for k, v in changed.evals.items() if k != cell and k[2] != cell[2]} == {
        k: v for k, v in with_rules.evals.items() if k != cell and k[2] != cell[2]
    }
    with pytest.raises(ValueError, match="rule setting"):
        build_graph(dataclasses.replace(tiny, rule_settings=("clearence",)))
    # random switching may copy a rule's rate
    matched = build_graph(dataclasses.replace(tiny, random_switch_match=("clearance",)))
    random = matched.tasks[matched.evals[0, "circle_crossing", "random switching (clearance rate)"]]
    assert random.params["proposed"] == matched.evals[cell]


def test_ray_missing_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'sb3-crowdswitch\[ray\]'"):
        make_executor("ray")
    with pytest.raises(ImportError, match="--executor local"):
        cli.main(["sweep", "--out", str(tmp_path), "--preset", "tiny", "--executor", "ray"])
    assert not (tmp_path / "cache").exists()  # refused before any work
    assert "pip install" in RAY_MISSING
    with pytest.raises(ValueError, match="--executor ray"):
        make_executor("local", address="auto")


def _fail_one_flow(monkeypatch, setting: str, seed: int) -> None:
    real = sweep_tasks._RUNNERS["flow"]

    def flaky(params, key, cache, progress):
        if params["setting"] == setting and params["hparams"]["seed"] == seed:
            raise RuntimeError("simulated worker failure")
        return real(params, key, cache, progress)

    monkeypatch.setitem(sweep_tasks._RUNNERS, "flow", flaky)


def _descendants(graph, key: str) -> set[str]:
    found = {key}
    for other, task in graph.tasks.items():  # topological order: one pass reaches every descendant
        if found.intersection(task.deps):
            found.add(other)
    return found


def test_failed_sweep_resumes_with_only_what_was_missing(tiny, tmp_path, monkeypatch):
    preset = dataclasses.replace(tiny, scenarios={"circle_crossing": tiny.scenarios["circle_crossing"]})
    storage = Storage.at(tmp_path)
    graph = build_graph(preset)
    failed = graph.flows[1, "paper"]
    missing = _descendants(graph, failed)
    assert len(missing) == 3  # the flow, its proposed evaluation and the random switching at its rate
    with monkeypatch.context() as patch:
        _fail_one_flow(patch, "paper", 1)
        with pytest.raises(TaskFailed, match="rerun"):
            execute(preset, storage, progress=False)
    assert {k for k, t in graph.tasks.items() if not t.done(storage)} == missing
    _, timings = execute(preset, storage, progress=False)
    assert timings["flow"] > 0 and "awac" not in timings  # only the missing stages ran
    assert all(t.done(storage) for t in graph.tasks.values())
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "cache").iterdir()}
    _, timings = execute(preset, storage, progress=False)
    assert set(timings) == {"tasks (wall)"}  # a complete sweep reruns nothing
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "cache").iterdir()} == stamps


def _results(out) -> dict:
    document = json.loads((out / "results.json").read_text())
    document.pop("meta")
    return document


@pytest.mark.slow
@pytest.mark.skipif(not HAS_RAY, reason=NO_RAY)
def test_ray_sweep_equals_the_local_one(tmp_path, monkeypatch):
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    local = run_sweep(tmp_path / "local", preset="tiny", progress=False)
    ray_run = run_sweep(tmp_path / "ray", preset="tiny", executor="ray", num_cpus=2, progress=False)
    assert ray_run["meta"]["executor"] == "ray"
    assert _results(tmp_path / "ray") == _results(tmp_path / "local")
    assert set(local["per_seed"]) == {"0", "1"}
    tables = (tmp_path / "ray" / "tables.md").read_text()
    assert "± " in tables and "seed 1" in tables
    assert all((tmp_path / "ray" / f).stat().st_size > 10_000 for f in ray_run["meta"]["figures"])


@pytest.mark.skipif(not HAS_RAY, reason=NO_RAY)
def test_ray_tasks_equal_local_tasks(tiny, tmp_path):
    """The fast variant: the rule-based evaluations and one AWAC model, on Ray with 2 CPUs and here."""
    preset = dataclasses.replace(
        tiny, seeds=(0,), scenarios={"circle_crossing": tiny.scenarios["circle_crossing"]}
    )
    graph = build_graph(preset)
    wanted = {graph.evals[0, "circle_crossing", m] for m in ("ORCA", "Linear")} | {graph.awac[0]}
    chosen = {k: t for k, t in graph.tasks.items() if k in wanted or t.stage == "dataset"}
    outputs = {}
    for name in ("local", "ray"):
        storage = Storage(str(tmp_path / name / "cache"), str(tmp_path / name / "datasets"))
        executor = make_executor(name, num_cpus=2) if name == "ray" else make_executor(name)
        reports = executor.run(chosen, storage, progress=False)
        assert {r["key"] for r in reports} == set(chosen)
        outputs[name] = _contents(tmp_path / name / "cache", chosen.values())
    assert outputs["ray"] == outputs["local"]


def _contents(root, tasks) -> dict[str, str]:
    """A digest of every array a task stored (zip archives carry write times: compare what is inside)."""
    digests = {}
    for task in tasks:
        for name in task.outputs:
            if name.endswith(".npz"):
                with np.load(root / name, allow_pickle=False) as data:
                    arrays = {k: data[k] for k in data.files}
            elif name.endswith(".safetensors"):
                arrays = load_file(root / name)
            else:
                continue
            digest = hashlib.sha256()
            for key in sorted(arrays):
                digest.update(key.encode() + np.ascontiguousarray(arrays[key]).tobytes())
            digests[name] = digest.hexdigest()
    return digests


@pytest.mark.skipif(not HAS_RAY, reason=NO_RAY)
@pytest.mark.skipif(shutil.which("ss") is None, reason="needs `ss` (iproute2) to list listening sockets")
def test_private_ray_instance_listens_on_loopback_only():
    executor = make_executor("ray", num_cpus=1)
    assert executor._init()
    try:
        ray = executor.ray
        assert ray.get(ray.remote(lambda: 1).remote()) == 1
        listening = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True, check=True).stdout
        ray_sockets = [
            line.split()[3]
            for line in listening.splitlines()
            if any(name in line for name in ("raylet", "gcs_server", "ray::", f"pid={os.getpid()},"))
        ]
    finally:
        ray.shutdown()
    assert ray_sockets, "no Ray socket found"
    outside = [addr for addr in ray_sockets if not addr.rsplit(":", 1)[0].strip("[]").endswith("127.0.0.1")]
    assert not outside, f"Ray listens beyond loopback: {outside}"


def test_local_pool_keeps_busy_threads_within_the_cores(monkeypatch):
    # two 2-thread fits side by side on 2 cores would crawl (their threads wait for each other): the pool
    # runs a task only while the threads already busy leave room for it
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace

    from sb3_crowdswitch.sweep import executors

    lock, state = threading.Lock(), {"busy": 0, "peak": 0}

    def fake_run(task, storage):
        with lock:
            state["busy"] += task.threads
            state["peak"] = max(state["peak"], state["busy"])
        time.sleep(0.05)
        with lock:
            state["busy"] -= task.threads
        return {"key": task.key, "label": task.key, "computed": True, "seconds": 0.05}

    monkeypatch.setattr(executors, "run_task", fake_run)
    tasks = [
        SimpleNamespace(key=f"t{i}", label=f"t{i}", threads=t, deps=())
        for i, t in enumerate([2, 1, 2, 1, 1, 2, 1])
    ]
    bar, failed = executors.Progress(len(tasks), 0, False), set()
    with ThreadPoolExecutor(4) as pool:
        executors.LocalExecutor._share_cores(pool, tasks, None, bar, failed, cores=2)
    assert state["peak"] == 2 and not failed
    assert sorted(r["key"] for r in bar.computed) == sorted(t.key for t in tasks)


def test_local_pool_starts_each_task_once_its_inputs_are_done(monkeypatch):
    # no barrier between dependency levels: "after_fast" runs while "slow" (of the first level) still runs;
    # a task whose input failed never runs, nor do the tasks reading it
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace

    from sb3_crowdswitch.sweep import executors

    lock, events = threading.Lock(), []

    def fake_run(task, storage):
        with lock:
            events.append(("start", task.key))
        time.sleep({"slow": 0.4}.get(task.key, 0.02))
        with lock:
            events.append(("end", task.key))
        if task.key == "broken":
            raise RuntimeError("no")
        return {"key": task.key, "label": task.key, "computed": True, "seconds": 0.0}

    monkeypatch.setattr(executors, "run_task", fake_run)

    def task(key, *deps):
        return SimpleNamespace(key=key, label=key, threads=1, deps=deps)

    tasks = [
        task("slow"),
        task("fast"),
        task("broken"),
        task("after_fast", "fast", "stored"),  # "stored": an input outside the pending tasks, done already
        task("after_broken", "broken"),
        task("after_after_broken", "after_broken"),
    ]
    bar, failed = executors.Progress(len(tasks), 0, False), set()
    with ThreadPoolExecutor(2) as pool:
        executors.LocalExecutor._share_cores(pool, tasks, None, bar, failed, cores=2)
    assert failed == {"broken", "after_broken", "after_after_broken"}
    started = [key for kind, key in events if kind == "start"]
    assert "after_broken" not in started and "after_after_broken" not in started
    assert (
        events.index(("end", "fast")) < events.index(("start", "after_fast")) < events.index(("end", "slow"))
    )


def test_local_pool_lets_no_evaluation_overtake_a_fit_waiting_for_cores(monkeypatch):
    # the fits are the sweep's critical path: a 2-thread fit that is ready waits for both cores, and the
    # 1-thread tasks after it in the graph wait with it instead of taking the core that frees first
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace

    from sb3_crowdswitch.sweep import executors

    lock, started = threading.Lock(), []

    def fake_run(task, storage):
        with lock:
            started.append(task.key)
        time.sleep({"long": 0.3}.get(task.key, 0.03))
        return {"key": task.key, "label": task.key, "computed": True, "seconds": 0.0}

    monkeypatch.setattr(executors, "run_task", fake_run)
    tasks = [SimpleNamespace(key="data", label="data", threads=1, deps=())]
    tasks.append(SimpleNamespace(key="long", label="long", threads=1, deps=()))
    tasks.append(SimpleNamespace(key="fit", label="fit", threads=2, deps=("data",)))
    tasks += [SimpleNamespace(key=f"eval{i}", label=f"eval{i}", threads=1, deps=()) for i in range(4)]
    bar, failed = executors.Progress(len(tasks), 0, False), set()
    with ThreadPoolExecutor(2) as pool:
        executors.LocalExecutor._share_cores(pool, tasks, None, bar, failed, cores=2)
    assert started == ["data", "long", "fit", "eval0", "eval1", "eval2", "eval3"] and not failed
