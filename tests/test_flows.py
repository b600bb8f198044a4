"""Graph normalizing flow and FlowAdministrator: invertibility, log-det, batching, invariances, persistence."""

import copy
import math

import numpy as np
import pytest
import torch
from crowds import TINY, assert_round_trip, crowd_states, row

from sb3_crowdswitch import FlowAdministrator
from sb3_crowdswitch.flows import GraphFlow, block_masks, crowd_graph
from sb3_crowdswitch.flows.administrator import SETTINGS
from sb3_crowdswitch.flows.scores import sums_and_peaks

torch.set_num_threads(1)


def randomised_flow(
    dim: int = 4, depth: int = 2, seed: int = 0, dtype=torch.float64, noise: float = 0.3
) -> GraphFlow:
    """A flow whose couplings are far from the identity (the zero-initialised heads get random weights)."""
    torch.manual_seed(seed)
    flow = GraphFlow(dim, depth=depth, hidden=16, heads=2).to(dtype)
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(noise * torch.randn_like(p))
    return flow.eval()


@pytest.fixture(scope="module")
def adm() -> FlowAdministrator:
    return FlowAdministrator(**TINY).fit(crowd_states(400, seed=1))


# ----------------------------------------------------------------------------------------------- flow
# float32 round trips lose ~1e-6 relative per coupling, so the float32 case uses milder random weights
@pytest.mark.parametrize("dtype, noise, tol", [(torch.float32, 0.1, 1e-5), (torch.float64, 0.3, 1e-12)])
def test_flow_is_invertible(dtype, noise, tol):
    flow = randomised_flow(dtype=dtype, noise=noise)
    torch.manual_seed(1)
    x, edge_index, _ = crowd_graph(torch.randn(8, 5, 4, dtype=dtype), torch.rand(8, 5) > 0.3)
    with torch.no_grad():
        z, log_det = flow(x, edge_index)
        back = flow.inverse(z, edge_index)
    assert (z - x).abs().max() > 0.1  # the flow is not the identity
    torch.testing.assert_close(back, x, atol=tol, rtol=tol)
    assert torch.isfinite(log_det).all()


def test_fitted_flow_round_trips_real_states(adm):
    x, valid, _ = adm._node_features(*[crowd_states(50, seed=21)[k] for k in ("humans", "mask")])
    nodes, edge_index, _ = crowd_graph(x, valid)
    with torch.no_grad():
        back = adm.flow.inverse(adm.flow(nodes, edge_index)[0], edge_index)
    torch.testing.assert_close(back, nodes, atol=1e-5, rtol=1e-5)


def test_log_det_matches_autograd_jacobian():
    flow = randomised_flow(depth=2, seed=3)
    x, edge_index, _ = crowd_graph(
        torch.randn(1, 3, 4, dtype=torch.float64), torch.ones(1, 3, dtype=torch.bool)
    )

    def f(flat):
        return flow(flat.reshape(3, 4), edge_index)[0].reshape(-1)

    jac = torch.autograd.functional.jacobian(f, x.reshape(-1))
    sign, logabs = torch.linalg.slogdet(jac)
    assert sign > 0
    _, log_det = flow(x, edge_index)
    torch.testing.assert_close(log_det.sum(), logabs, atol=1e-8, rtol=1e-8)


def test_masks_are_on_features_and_each_block_uses_b_then_its_complement():
    masks = block_masks(4, 3)
    assert [m.tolist() for m in masks] == [
        [True, True, False, False],
        [True, False, True, False],
        [True, False, False, True],
    ]
    flow = GraphFlow(4, depth=3)
    for k, mask in enumerate(masks):
        first, second = flow.couplings[2 * k], flow.couplings[2 * k + 1]
        assert first.cond_idx.tolist() == mask.nonzero().flatten().tolist()
        assert second.cond_idx.tolist() == (~mask).nonzero().flatten().tolist()


def test_untrained_flow_starts_at_identity_and_scales_are_bounded():
    flow = GraphFlow(4, depth=2, scale_clamp=1.5)
    x, edge_index, _ = crowd_graph(torch.randn(4, 5, 4), torch.ones(4, 5, dtype=torch.bool))
    z, log_det = flow(x, edge_index)
    torch.testing.assert_close(z, x)
    assert log_det.abs().max() == 0
    big = randomised_flow()
    with torch.no_grad():
        for p in big.parameters():
            p.mul_(50.0)
        _, log_det = big(x.double() * 100, edge_index)
    # 4 couplings, 2 transformed features each, |log-scale| < 2 per feature
    assert log_det.abs().max() <= 4 * 2 * 2.0


def test_crowd_graph_is_fully_connected_with_self_loops():
    valid = torch.tensor(
        [[True, False, True, True], [False, False, False, False], [True, False, False, False]]
    )
    features = torch.arange(3 * 4 * 2, dtype=torch.float32).reshape(3, 4, 2)
    x, edge_index, batch = crowd_graph(features, valid)
    assert x.shape == (4, 2) and batch.tolist() == [0, 0, 0, 2]
    torch.testing.assert_close(x, features[valid])
    edges = set(map(tuple, edge_index.t().tolist()))
    assert edges == {(i, j) for i in range(3) for j in range(3)} | {(3, 3)}
    # the uniform fast path builds the same graph as the general one
    full = torch.ones(2, 3, dtype=torch.bool)
    _, fast, _ = crowd_graph(torch.zeros(2, 3, 2), full)
    assert set(map(tuple, fast.t().tolist())) == {
        (i + o, j + o) for o in (0, 3) for i in range(3) for j in range(3)
    }


# ------------------------------------------------------------------------------------- administrator
def test_fit_sets_threshold_and_score_shapes(adm):
    obs = crowd_states(7, seed=9)
    batch = adm.score(obs)
    assert batch.shape == (7,) and batch.dtype == np.float64 and np.isfinite(batch).all()
    single = adm.score(row(obs, 0))
    assert isinstance(single, float) and np.ndim(single) == 0
    assert math.isfinite(adm.threshold) and adm.exit_threshold <= adm.threshold
    assert adm.fit_info_["epochs"] >= 1 and adm.fit_info_["val_states"] > 0


def test_batch_scores_equal_single_scores(adm):
    obs = crowd_states(12, seed=4)
    batch = adm.score(obs)
    singles = np.array([adm.score(row(obs, b)) for b in range(12)])
    np.testing.assert_allclose(batch, singles, rtol=1e-5, atol=1e-5)
    listed = adm.score([row(obs, b) for b in range(12)])
    np.testing.assert_allclose(listed, batch, rtol=0, atol=1e-12)


def test_score_is_permutation_invariant_and_ignores_padding(adm):
    obs = crowd_states(20, seed=5, min_humans=3)
    base = adm.score(obs)
    rng = np.random.default_rng(0)
    shuffled = {k: v.copy() for k, v in obs.items()}
    for b in range(20):
        order = rng.permutation(6)  # moves padded rows between real ones too
        shuffled["humans"][b] = obs["humans"][b, order]
        shuffled["mask"][b] = obs["mask"][b, order]
    np.testing.assert_allclose(adm.score(shuffled), base, rtol=1e-5, atol=1e-5)
    garbage = {k: v.copy() for k, v in obs.items()}
    pad = garbage["mask"] < 0.5
    garbage["humans"][pad] = rng.normal(0, 1e3, size=(pad.sum(), 7))
    garbage["humans"][pad, 0] = np.nan
    np.testing.assert_array_equal(adm.score(garbage), base)


def test_empty_crowd_rule(adm):
    obs = crowd_states(3, seed=6)
    obs["mask"][1] = 0.0
    obs["humans"][1] = 0.0
    scores = adm.score(obs)
    assert scores[1] == -math.inf and np.isfinite(scores[[0, 2]]).all()
    assert adm.score(row(obs, 1)) == -math.inf
    assert adm.configure(empty_score=math.inf).score(row(obs, 1)) == math.inf


def test_no_pedestrian_rows_and_empty_batches(adm):
    # human_num=0 gives zero pedestrian rows, not padded ones: the same rule, no flow needed
    single = {"humans": np.zeros((0, 7), np.float32), "mask": np.zeros(0, np.float32)}
    assert adm.score(single) == adm.empty_score and isinstance(adm.score(single), float)
    batch = {"humans": np.zeros((3, 0, 7), np.float32), "mask": np.zeros((3, 0), np.float32)}
    np.testing.assert_array_equal(adm.score(batch), [adm.empty_score] * 3)
    assert adm.configure(empty_score=math.inf).score(single) == math.inf
    empty = {"humans": np.zeros((0, 5, 7), np.float32), "mask": np.zeros((0, 5), np.float32)}
    assert adm.score(empty).shape == (0,)


def test_traced_single_crowd_flow_is_bit_identical_to_the_eager_flow(adm):
    def eager(admin, x, valid):
        return sums_and_peaks(*admin.flow.latent_terms(x, valid), valid)

    obs = crowd_states(30, max_humans=6, seed=17)
    obs["mask"][3] = 0.0  # an empty crowd in padded slots too
    obs["mask"][4:8] = 1.0  # and crowds without padding (their trace masks nothing)
    padded = set()
    for b in range(30):
        x, valid, _ = adm._node_features(obs["humans"][b : b + 1], obs["mask"][b : b + 1])
        padded.add(bool(valid.all()))
        with torch.inference_mode():
            for _ in range(3):  # the trace's executor optimises on later runs: compare those too
                assert torch.equal(adm._graph_terms(x, valid), eager(adm, x, valid))
    # one shape, one trace with padding and one without
    assert padded == {False, True} and adm._traces is not None and len(adm._traces._traces) == 2
    # a new fit replaces the flow: its traces are rebuilt, not reused
    refit = copy.copy(adm)
    refit.flow = copy.deepcopy(adm.flow)
    with torch.no_grad():
        next(refit.flow.parameters()).add_(0.1)
    x, valid, _ = adm._node_features(obs["humans"][:1], obs["mask"][:1])
    with torch.inference_mode():
        new, old = refit._graph_terms(x, valid), adm._graph_terms(x, valid)
        assert torch.equal(new, eager(refit, x, valid)) and not torch.equal(new, old)


def test_crowds_without_padding_skip_the_masks_bit_identically(adm):
    # valid None (every node valid) leaves out masking ops that change no value: the same terms, bit for bit
    obs = crowd_states(40, max_humans=5, seed=19)
    obs["mask"][:] = 1.0
    x, valid, _ = adm._node_features(obs["humans"], obs["mask"])
    with torch.inference_mode():
        for rows in (slice(0, 1), slice(0, 40)):
            masked = sums_and_peaks(*adm.flow.latent_terms(x[rows], valid[rows]), valid[rows])
            assert torch.equal(sums_and_peaks(*adm.flow.latent_terms(x[rows], None), None), masked)
            assert torch.equal(adm._graph_terms(x[rows], valid[rows]), masked)


def test_non_finite_pedestrian_scores_nan(adm):
    obs = crowd_states(3, seed=7)
    obs["humans"][2, 0, 1] = np.inf
    scores = adm.score(obs)
    assert np.isnan(scores[2]) and np.isfinite(scores[:2]).all()


def test_score_modes_and_normalisations(adm):
    obs = crowd_states(30, seed=8)
    counts = obs["mask"].sum(axis=1)
    total = adm.configure(score_mode="latent", normalize="sum").score(obs)
    np.testing.assert_allclose(
        adm.configure(score_mode="latent", normalize="node").score(obs), total / counts, rtol=1e-6
    )
    m, s = adm.node_stats_["latent"]
    np.testing.assert_allclose(
        adm.configure(score_mode="latent", normalize="zstat").score(obs),
        (total - counts * m) / (np.sqrt(counts) * s),
        rtol=1e-5,
        atol=1e-6,
    )
    nll = adm.configure(score_mode="nll", normalize="sum").score(obs)
    assert not np.allclose(nll, total)
    # the latent score of a standard-normal flow output is at least the prior's normaliser
    assert (total >= 0.5 * counts * 4 * math.log(2 * math.pi) - 1e-6).all()


def test_max_normalisation_is_the_least_familiar_pedestrian(adm):
    obs = crowd_states(30, seed=8, min_humans=2)
    for mode in ("latent", "nll"):
        peak = adm.configure(score_mode=mode, normalize="max").score(obs)
        mean = adm.configure(score_mode=mode, normalize="node").score(obs)
        assert (peak >= mean - 1e-9).all() and (peak > mean + 1e-6).any()
        # the maximum and the sum agree for a crowd of one
        one = {k: v.copy() for k, v in obs.items()}
        one["mask"][:, 1:] = 0.0
        np.testing.assert_allclose(
            adm.configure(score_mode=mode, normalize="max").score(one),
            adm.configure(score_mode=mode, normalize="sum").score(one),
            rtol=1e-9,
        )
    # one pedestrian far outside the training crowds flags the state, however familiar the others are
    odd = {k: v.copy() for k, v in obs.items()}
    odd["humans"][:, 0, :2] = [0.02, 0.0]
    odd["humans"][:, 0, 2:4] = [-4.0, 3.0]
    assert (adm.configure(normalize="max").score(odd) > adm.configure(normalize="max").score(obs)).all()
    broken = {k: v.copy() for k, v in obs.items()}
    broken["humans"][3, 1, 2] = np.nan
    peak = adm.configure(normalize="max").score(broken)
    assert np.isnan(peak[3]) and np.isfinite(np.delete(peak, 3)).all()  # fails safe, alone


def test_sensing_radius_ignores_the_crowd_beyond_it():
    data = crowd_states(400, seed=1)
    near = FlowAdministrator(**TINY, sensing_radius=3.0).fit(data)
    assert near.fit_info_["skipped_states"] > 0  # states with nobody within 3 m carry no density
    obs = crowd_states(20, seed=14, min_humans=3)
    moved = {k: v.copy() for k, v in obs.items()}
    dist = np.hypot(obs["humans"][..., 0], obs["humans"][..., 1])
    far = (dist > 3.0) & (obs["mask"] > 0.5)
    assert far.any() and (~far & (obs["mask"] > 0.5)).any()
    moved["humans"][far, :2] *= 1.5  # farther still, and faster
    moved["humans"][far, 2:4] = 1.7
    np.testing.assert_array_equal(near.score(moved), near.score(obs))
    alone = {k: v.copy() for k, v in obs.items()}
    alone["humans"][..., :2] = np.where(dist[..., None] > 3.0, alone["humans"][..., :2], 4.0)
    assert (near.score(alone) == -math.inf).all()  # nobody within range: the empty-crowd rule
    assert not np.array_equal(FlowAdministrator(**TINY).fit(data).score(moved), near.score(moved))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="sensing_radius"):
            FlowAdministrator(sensing_radius=bad)
    with pytest.raises(ValueError, match="within 0.01 m"):
        FlowAdministrator(**TINY, sensing_radius=0.01).fit(data)
    nan_row = {k: v.copy() for k, v in obs.items()}
    nan_row["humans"][0, 0, 0] = np.nan  # an unknown position is not "out of range": fail safe
    assert np.isnan(near.score(nan_row)[0])


def test_obstacles_in_range_are_unfamiliar(adm):
    obs = crowd_states(4, seed=15)
    base = adm.score(obs)
    edges = np.zeros((4, 3, 4), dtype=np.float32)
    edges[:, 0] = [2.0, -1.0, 2.0, 1.0]  # a wall 2 m ahead (the robot sits at the origin)
    edges[:, 1] = [0.0, 9.0, 1.0, 9.0]  # 9 m away
    emask = np.array([[1, 1, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0]], dtype=np.float32)
    walled = {**obs, "obstacles": edges, "obstacle_mask": emask}
    scores = adm.score(walled)
    assert (scores[[0, 1, 3]] == math.inf).all() and scores[2] == base[2]  # no radius: any real edge counts
    local = copy.copy(adm)
    local.config = adm.config.replace(sensing_radius=4.0)  # the same flow, judged within 4 m
    ranged = local.score(walled)
    assert ranged[0] == ranged[3] == math.inf
    np.testing.assert_array_equal(ranged[[1, 2]], local.score(obs)[[1, 2]])  # far or padded edges: no effect
    assert (adm.configure(obstacle_score=-math.inf).score(walled) == base).all()
    broken = {**walled, "obstacles": edges.copy()}
    broken["obstacles"][3, 0, 1] = np.nan
    assert (
        np.isnan(adm.score(broken)[3])
        and np.isfinite(adm.configure(obstacle_score=-math.inf).score(obs)).all()
    )
    assert adm.score([row(walled, b) for b in range(4)]).tolist() == scores.tolist()
    with pytest.raises(ValueError, match="obstacle_score"):
        FlowAdministrator(obstacle_score=math.nan)


def test_zstat_is_comparable_across_crowd_sizes():
    # on familiar data the z-statistic's quantile threshold flags small and large crowds alike, the sum does not
    adm = FlowAdministrator(**{**TINY, "max_epochs": 8}, false_alarm=0.1).fit(crowd_states(1500, seed=2))
    test = crowd_states(3000, seed=3)
    counts = test["mask"].sum(axis=1)
    small, large = counts <= 2, counts >= 5
    z = adm.score(test)
    total_adm = adm.configure(normalize="sum")
    total = total_adm.score(test)
    z_gap = abs(np.mean(z[small] > adm.threshold) - np.mean(z[large] > adm.threshold))
    sum_gap = abs(np.mean(total[small] > total_adm.threshold) - np.mean(total[large] > total_adm.threshold))
    assert z_gap < 0.1 < sum_gap


def test_threshold_modes(adm):
    train = adm.configure(threshold_mode="mean", normalize="sum", score_mode="latent")
    scores = train.scores_of(train.calibration_["train"])
    assert train.threshold == pytest.approx(scores.mean())
    assert train.exit_threshold == train.threshold
    quant = adm.configure(threshold_mode="quantile", false_alarm=0.1, exit_false_alarm=0.3)
    val = quant.scores_of(quant.calibration_["val"])
    assert np.mean(val > quant.threshold) <= 0.1
    assert np.mean(val > quant.exit_threshold) <= 0.3 and quant.exit_threshold < quant.threshold
    # configure() returns a copy that shares the flow and leaves the original alone
    assert quant.flow is adm.flow and adm.threshold != quant.threshold
    with pytest.raises(ValueError, match="decision settings"):
        adm.configure(depth=3)


def test_paper_and_calibrated_settings():
    paper = FlowAdministrator.paper()
    assert (paper.score_mode, paper.normalize, paper.threshold_mode) == ("latent", "sum", "mean")
    assert paper.exit_false_alarm is None and paper.min_dwell == 1
    default = FlowAdministrator()
    assert default.setting == "calibrated"
    for key, value in SETTINGS["calibrated"].items():
        assert getattr(default, key) == value
    local = FlowAdministrator(setting="local")
    for key, value in SETTINGS["local"].items():
        assert getattr(local, key) == value
    assert local.sensing_radius == 4.0 and default.sensing_radius is None and paper.sensing_radius is None
    assert FlowAdministrator(setting="local", sensing_radius=None).sensing_radius is None
    assert FlowAdministrator.paper(exit_false_alarm=0.2, threshold_mode="quantile").exit_false_alarm == 0.2
    with pytest.raises(ValueError):
        FlowAdministrator(setting="nope")
    with pytest.raises(ValueError):
        FlowAdministrator(score_mode="logpz")


def test_fit_is_seeded_and_deterministic():
    data = crowd_states(300, seed=11)
    probe = crowd_states(10, seed=12)
    a = FlowAdministrator(**TINY, seed=3).fit(data).score(probe)
    b = FlowAdministrator(**TINY, seed=3).fit(data).score(probe)
    c = FlowAdministrator(**TINY, seed=4).fit(data).score(probe)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_save_load_gives_identical_scores(adm, tmp_path):
    path = tmp_path / "flow.pt"
    obs = crowd_states(15, seed=13)
    loaded = assert_round_trip(adm, FlowAdministrator.load, path, obs)
    # the stored calibration scores let a loaded administrator switch threshold mode without data
    assert loaded.configure(threshold_mode="mean").threshold == adm.configure(threshold_mode="mean").threshold
    assert loaded.configure(normalize="max").threshold == adm.configure(normalize="max").threshold
    local = FlowAdministrator(**TINY, setting="local", sensing_radius=3.5).fit(crowd_states(300, seed=2))
    local.save(tmp_path / "local.pt")
    again = FlowAdministrator.load(tmp_path / "local.pt")
    assert again.sensing_radius == 3.5 and again.normalize == "max"
    np.testing.assert_array_equal(again.score(obs), local.score(obs))
    # files of another format version are refused by name, not misread
    blob = torch.load(path, weights_only=True)
    blob["version"] = 1
    torch.save(blob, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="file version 1"):
        FlowAdministrator.load(tmp_path / "old.pt")


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no FlowAdministrator file"):
        FlowAdministrator.load(tmp_path / "missing.pt")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable FlowAdministrator"):
        FlowAdministrator.load(broken)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="not a FlowAdministrator file"):
        FlowAdministrator.load(foreign)
    with pytest.raises(RuntimeError, match="fit"):
        FlowAdministrator(**TINY).save(tmp_path / "unfitted.pt")


def test_truncated_file_is_a_clear_error(adm, tmp_path):
    path = tmp_path / "flow.pt"
    adm.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="FlowAdministrator"):
        FlowAdministrator.load(path)


def test_fit_from_minari_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    from sb3_crowdswitch.datasets import collect

    ds = collect("crowdsim/SquareCrossing-v0", 6)
    adm = FlowAdministrator(**TINY).fit(ds, progress_bar=True)
    # whole episodes are held out
    assert adm.fit_info_["val_states"] > 0 and adm.fit_info_["states"] == ds.total_steps + ds.total_episodes
    episode = next(ds.iterate_episodes())
    scores = adm.score({k: episode.observations[k] for k in ("humans", "mask")})
    assert scores.shape == (len(episode.observations["humans"]),) and np.isfinite(scores).all()


def test_fit_rejects_constant_features_and_bad_data():
    with pytest.raises(ValueError, match="constant"):
        still = crowd_states(50)
        still["humans"][..., 2:4] = 0.0
        FlowAdministrator(**TINY, features="cartesian").fit(still)
    empty = crowd_states(10)
    empty["mask"][:] = 0
    with pytest.raises(ValueError, match="at least 2"):
        FlowAdministrator(**TINY).fit(empty)
    with pytest.raises(TypeError, match="crowd observation"):
        FlowAdministrator(**TINY).fit(np.zeros((10, 4)))


@pytest.mark.parametrize("crowds", [16, 64])  # both code paths of the dense attention (few / many crowds)
def test_dense_backend_equals_pyg_gatv2conv(crowds):
    flow = randomised_flow(dtype=torch.float64, noise=0.2)
    obs = crowd_states(crowds, seed=30)
    x = torch.from_numpy(obs["humans"][..., :4].astype(np.float64))
    valid = torch.from_numpy(obs["mask"] > 0.5)
    valid[3] = False  # an empty crowd too
    x[~valid] = 0.0
    z_dense, ld_dense = flow(x, valid)
    nodes, edge_index, _ = crowd_graph(x, valid)
    z_pyg, ld_pyg = flow(nodes, edge_index)
    torch.testing.assert_close(z_dense[valid], z_pyg, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(ld_dense[valid], ld_pyg, atol=1e-10, rtol=1e-10)
    assert (ld_dense[~valid] == 0).all()
    torch.testing.assert_close(flow.inverse(z_dense, valid)[valid], x[valid], atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("normalize", ["zstat", "max"])
def test_administrator_backends_agree(adm, normalize):
    obs = crowd_states(25, seed=31)
    obs["mask"][4] = 0.0  # an empty crowd in the batch
    dense = adm.configure(normalize=normalize)
    pyg = copy.copy(dense)
    pyg.config = dense.config.replace(backend="pyg")
    np.testing.assert_allclose(pyg.score(obs), dense.score(obs), rtol=1e-5, atol=1e-5)


def test_calibrate_on_new_familiar_data(adm):
    fresh = crowd_states(500, seed=40)
    calibrated = copy.copy(adm).calibrate(fresh)
    scores = calibrated.score(fresh)
    assert np.mean(scores > calibrated.threshold) <= calibrated.false_alarm
    assert np.mean(scores > calibrated.exit_threshold) <= calibrated.exit_false_alarm


def test_a_reused_fit_equals_fitting_that_setting_from_scratch():
    from sb3_crowdswitch.switch_settings import fit_signature, reuse_fit

    states = crowd_states(300, seed=4)
    paper_hp, calibrated_hp = {**TINY, "setting": "paper"}, {**TINY, "setting": "calibrated"}
    assert (
        fit_signature(paper_hp) == fit_signature(calibrated_hp) != fit_signature({**TINY, "setting": "local"})
    )
    assert fit_signature({**calibrated_hp, "members": 3}) is None
    paper = FlowAdministrator(**paper_hp).fit(states)
    reused = reuse_fit(paper, calibrated_hp)
    fresh = FlowAdministrator(**calibrated_hp).fit(states)
    assert reused.setting == "calibrated" and paper.setting == "paper"
    assert reused.get_hparams() == fresh.get_hparams()
    assert (reused.threshold, reused.exit_threshold) == (fresh.threshold, fresh.exit_threshold)
    assert reused.threshold != paper.threshold
    obs = crowd_states(40, seed=9)
    np.testing.assert_array_equal(reused.score(obs), fresh.score(obs))
    for name, tensor in fresh.flow.state_dict().items():
        assert torch.equal(reused.flow.state_dict()[name], tensor)
    with pytest.raises(ValueError, match="needs a fit of its own"):
        reuse_fit(paper, {**TINY, "setting": "local"})


def _einsum_logits(x_r, x_l, att, slope):
    """The oracle: GATv2's pair logits as plain autograd ops (what ``_PairLogits`` must match bit for bit)."""
    pair = torch.nn.functional.leaky_relu(x_r.unsqueeze(2) + x_l.unsqueeze(1), slope)
    return torch.einsum("bijhc,hc->bijh", pair, att[0])


@pytest.mark.parametrize("threads", [1, 2])
def test_pair_logits_equal_einsum_forward_and_backward_to_the_bit(threads):
    from sb3_crowdswitch.flows.coupling import _PairLogits

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(3)
        x_r, x_l = (torch.randn(256, 5, 4, 16, generator=gen) for _ in range(2))
        att = torch.randn(1, 4, 16, generator=gen)
        upstream = torch.randn(256, 5, 5, 4, generator=gen)
        grads = []
        for logits_of in (_einsum_logits, _PairLogits.apply):
            inputs = [t.clone().requires_grad_() for t in (x_r, x_l, att)]
            logits = logits_of(*inputs, 0.2)
            # what a coupling does next: a softmax over the senders, on the layout the logits come in
            torch.softmax(logits, dim=2).mul(upstream).sum().backward()
            grads.append((logits.detach(), *(t.grad for t in inputs)))
        for ours, oracle in zip(grads[1], grads[0], strict=True):
            assert torch.equal(ours, oracle)
        assert grads[1][0].stride() == grads[0][0].stride()  # the next ops see the same layout
    finally:
        torch.set_num_threads(before)


def test_fit_steps_take_the_pair_logits_and_no_mask_without_padding(monkeypatch):
    from sb3_crowdswitch.flows import coupling

    calls = {"pair": 0, "masked": 0}
    pair_apply, masked_fill = coupling._PairLogits.apply, torch.Tensor.masked_fill

    def counted_pair(*args):
        calls["pair"] += 1
        return pair_apply(*args)

    def counted_fill(self, *args):
        calls["masked"] += 1
        return masked_fill(self, *args)

    monkeypatch.setattr(coupling._PairLogits, "apply", counted_pair)
    monkeypatch.setattr(torch.Tensor, "masked_fill", counted_fill)
    adm = FlowAdministrator(**{**TINY, "heads": 4})
    adm.flow = adm._build()
    x = torch.randn(256, 5, 4)
    full = torch.ones(256, 5, dtype=torch.bool)
    adm._loss(x, full).backward()
    assert calls == {"pair": 2, "masked": 0}  # both couplings, and a batch of full crowds masks nothing
    padded = full.clone()
    padded[:, 4] = False
    adm._loss(x, padded)
    assert calls == {"pair": 4, "masked": 2}


@pytest.mark.parametrize("hidden, heads", [(16, 2), (64, 4)])  # the tests' width and the default one
def test_merged_maps_without_autograd_give_the_bits_of_the_three_products(hidden, heads, monkeypatch):
    # without autograd a few crowds' GATv2 maps come from one product (coupling._merged_maps); training and
    # large batches keep the three products: both must give every crowd the same node terms, to the bit
    from sb3_crowdswitch.flows import coupling

    torch.manual_seed(3)
    flow = GraphFlow(4, depth=2, hidden=hidden, heads=heads)
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(0.3 * torch.randn_like(p))
    flow.eval()
    merged = []
    original = coupling._merged_maps
    monkeypatch.setattr(coupling, "_merged_maps", lambda *a: merged.append(1) or original(*a))
    obs = crowd_states(39, max_humans=5, seed=29)
    obs["mask"][::4] = 1.0  # crowds without padding (valid None) as well as padded ones
    x = torch.as_tensor(obs["humans"][..., :4] * 0.7)
    valid = torch.as_tensor(obs["mask"] > 0.5)
    for size in (1, 2, 5, 17, 39):
        for rows in (slice(0, size), slice(39 - size, 39)):
            graph = valid[rows] if not bool(valid[rows].all()) else None
            with torch.no_grad():
                count = len(merged)
                fast = flow.latent_terms(x[rows], graph)
                assert len(merged) > count  # the merged path ran
            with torch.enable_grad():
                count = len(merged)
                plain = flow.latent_terms(x[rows], graph)
                assert len(merged) == count
            for a, b in zip(fast, plain, strict=True):
                assert torch.equal(a, b.detach()), size


def test_a_trace_built_on_an_empty_crowd_still_masks_padded_ones(adm):
    # the attention mask must not depend on the data inside a trace: an empty crowd (every slot padded) first,
    # then a crowd of the same shape with padding, both through the single-crowd trace
    obs = crowd_states(2, max_humans=6, seed=23)
    obs["mask"][0] = 0.0
    obs["mask"][1] = 0.0
    obs["mask"][1, :3] = 1.0
    x, valid, _ = adm._node_features(obs["humans"], obs["mask"])
    fresh = copy.copy(adm)
    fresh._traces = None
    with torch.inference_mode():
        fresh._graph_terms(x[:1], valid[:1])  # builds the padded trace on the empty crowd
        eager = sums_and_peaks(*adm.flow.latent_terms(x[1:], valid[1:]), valid[1:])
        assert torch.equal(fresh._graph_terms(x[1:], valid[1:]), eager)
