"""Random crowd observations and a tiny flow configuration, shared by the administrator tests."""

import numpy as np

TINY = dict(depth=1, hidden=16, heads=2, max_epochs=4, batch_size=64, patience=2)


def crowd_states(n: int, max_humans: int = 6, seed: int = 0, min_humans: int = 1) -> dict[str, np.ndarray]:
    """Random crowd observations with varying crowd sizes (padded rows all zero, as the simulator pads)."""
    rng = np.random.default_rng(seed)
    humans = np.zeros((n, max_humans, 7), dtype=np.float32)
    mask = np.zeros((n, max_humans), dtype=np.float32)
    counts = rng.integers(min_humans, max_humans + 1, size=n)
    for b, count in enumerate(counts):
        pos = rng.uniform(-5, 5, size=(count, 2))
        vel = rng.normal(0, 0.6, size=(count, 2))
        humans[b, :count, :2], humans[b, :count, 2:4] = pos, vel
        humans[b, :count, 4] = 0.3
        humans[b, :count, 5] = np.hypot(pos[:, 0], pos[:, 1])
        humans[b, :count, 6] = 0.6
        mask[b, :count] = 1.0
    robot = np.tile(np.array([4.0, 1.0, 0.0, 0.3, 0.0, 0.0], dtype=np.float32), (n, 1))
    return {"robot": robot, "humans": humans, "mask": mask}


def row(obs: dict, b: int) -> dict:
    return {k: v[b] for k, v in obs.items()}


def assert_round_trip(admin, load, path, probe: dict):
    """``admin.save(path)`` then ``load(path)`` gives the same scores, thresholds and hyperparameters."""
    admin.save(path)
    loaded = load(path)
    np.testing.assert_array_equal(loaded.score(probe), admin.score(probe))
    assert (loaded.threshold, loaded.exit_threshold) == (admin.threshold, admin.exit_threshold)
    assert loaded.get_hparams() == admin.get_hparams()
    return loaded
