"""RelationalGraphExtractor: padding, permutation, empty crowds, spaces, and its place in the AWAC policies."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from toy_envs import crowd_space

from sb3_crowdswitch.awac.policies import MultiInputPolicy
from sb3_crowdswitch.extractors import RelationalGraphExtractor, is_crowd_observation_space

th.set_num_threads(1)

B, N = 16, 5


def make_obs(n_valid: np.ndarray, max_humans: int = N, seed: int = 0) -> dict[str, th.Tensor]:
    """Random crowd observations with the first ``n_valid[i]`` humans valid, zero padding after them."""
    gen = th.Generator().manual_seed(seed)
    batch = len(n_valid)
    mask = (th.arange(max_humans)[None, :] < th.as_tensor(n_valid)[:, None]).float()
    humans = th.randn(batch, max_humans, 7, generator=gen) * mask[..., None]
    return {"robot": th.randn(batch, 6, generator=gen), "humans": humans, "mask": mask}


@pytest.fixture
def extractor() -> RelationalGraphExtractor:
    th.manual_seed(0)
    return RelationalGraphExtractor(crowd_space(N))


def test_output_shape_and_defaults(extractor):
    out = extractor(make_obs(np.arange(B) % (N + 1)))
    assert out.shape == (B, 32) and extractor.features_dim == 32
    assert th.isfinite(out).all()


def test_padded_humans_have_exactly_no_influence(extractor):
    obs = make_obs(np.arange(B) % (N + 1))
    garbage = {k: v.clone() for k, v in obs.items()}
    padded = garbage["mask"] == 0
    garbage["humans"][padded] = th.tensor([1e6, -1e6, float("nan"), float("inf"), -float("inf"), 3.0, 7.0])
    assert th.equal(extractor(obs), extractor(garbage))


def test_padded_humans_get_zero_gradient(extractor):
    obs = make_obs(np.full(B, 2))
    obs["humans"].requires_grad_(True)
    extractor(obs).sum().backward()
    grad = obs["humans"].grad
    assert th.all(grad[:, 2:] == 0) and grad[:, :2].abs().sum() > 0


def test_padding_matches_an_unpadded_space(extractor):
    small = RelationalGraphExtractor(crowd_space(2))
    small.load_state_dict(extractor.state_dict())  # no parameter depends on max_humans
    obs = make_obs(np.full(B, 2))
    obs_small = {"robot": obs["robot"], "humans": obs["humans"][:, :2], "mask": obs["mask"][:, :2]}
    assert th.allclose(extractor(obs), small(obs_small), atol=1e-6)


def test_invariant_to_human_order(extractor):
    obs = make_obs(np.arange(B) % (N + 1))
    for seed in range(3):
        perm = th.randperm(N, generator=th.Generator().manual_seed(seed))  # also moves padded rows in between
        permuted = {"robot": obs["robot"], "humans": obs["humans"][:, perm], "mask": obs["mask"][:, perm]}
        assert th.allclose(extractor(obs), extractor(permuted), atol=1e-6)


def test_zero_humans_attend_only_to_the_robot(extractor):
    obs = make_obs(np.zeros(B, dtype=int))
    attention = extractor.similarity(
        th.cat([extractor.robot_mlp(obs["robot"])[:, None], th.zeros(B, N, 32)], dim=1),
        extractor.node_mask(obs["mask"]),
    )
    assert th.equal(attention[:, 0], th.nn.functional.one_hot(th.zeros(B, dtype=th.long), N + 1).float())
    # the robot-only graph: H <- ReLU(H W_l) + H on the robot embedding
    h = extractor.robot_mlp(obs["robot"])
    for layer in extractor.gcn:
        h = th.relu(layer(h)) + h
    out = extractor(obs)
    assert th.isfinite(out).all() and th.allclose(out, h, atol=1e-6)


def test_attention_is_a_distribution_over_valid_nodes(extractor):
    obs = make_obs(np.arange(B) % (N + 1))
    valid = extractor.node_mask(obs["mask"])
    x = th.randn(B, N + 1, 32)
    attention = extractor.similarity(x, valid)
    assert th.allclose(attention.sum(-1), th.ones(B, N + 1))
    assert th.all(attention.masked_select(~valid[:, None, :].expand_as(attention)) == 0)


def test_hyperparameters():
    ex = RelationalGraphExtractor(
        crowd_space(3), features_dim=24, x_dim=16, robot_hidden=(8, 8), human_hidden=(), num_layers=3
    )
    out = ex(make_obs(np.array([0, 1, 3]), max_humans=3))
    assert out.shape == (3, 24)
    assert len(ex.gcn) == 3 and ex.gcn[-1].weight.shape == (24, 16) and ex.w_a.shape == (16, 16)
    assert [m.out_features for m in ex.robot_mlp if isinstance(m, th.nn.Linear)] == [8, 8, 16]
    assert [m.out_features for m in ex.human_mlp if isinstance(m, th.nn.Linear)] == [16]
    with pytest.raises(ValueError, match="num_layers"):
        RelationalGraphExtractor(crowd_space(3), num_layers=0)


def _with(key: str, sub: spaces.Space, max_humans: int = N) -> spaces.Dict:
    return spaces.Dict({**crowd_space(max_humans).spaces, key: sub})


@pytest.mark.parametrize(
    ("space", "message"),
    [
        (spaces.Box(-1, 1, (6,)), "Dict"),
        (
            spaces.Dict(robot=spaces.Box(-1, 1, (6,)), humans=spaces.Box(-1, 1, (N, 7))),
            "missing \\['mask'\\]",
        ),
        (spaces.Dict({**crowd_space().spaces, "goal": spaces.Box(-1, 1, (2,))}), "unexpected \\['goal'\\]"),
        (_with("mask", spaces.Box(0, 1, (N + 1,))), "mask"),
        (_with("humans", spaces.Box(-1, 1, (N * 7,))), "2-D"),
        (_with("robot", spaces.Box(-1, 1, (2, 3))), "1-D"),
        (_with("mask", spaces.MultiBinary(N)), "Box"),
        (_with("humans", spaces.Box(-1, 1, (N, 7), dtype=np.int64)), "floating"),
    ],
)
def test_wrong_observation_space_is_a_clear_error(space, message):
    assert not is_crowd_observation_space(space)
    with pytest.raises(ValueError, match=message):
        RelationalGraphExtractor(space)


def test_is_crowd_observation_space():
    assert is_crowd_observation_space(crowd_space(5))
    assert is_crowd_observation_space(crowd_space(1))
    # RGL's unrotated tuples (robot 9, human 5) have the structure but not CrowdNav's rotated dims
    other_dims = spaces.Dict(
        robot=spaces.Box(-1, 1, (9,)), humans=spaces.Box(-1, 1, (N, 5)), mask=spaces.Box(0, 1, (N,))
    )
    assert not is_crowd_observation_space(other_dims)
    assert RelationalGraphExtractor(other_dims).features_dim == 32  # the extractor itself accepts them


def test_wrong_tensor_shapes_are_a_clear_error(extractor):
    obs = make_obs(np.full(4, 2))
    obs["humans"] = obs["humans"][:, :, :6]
    with pytest.raises(ValueError, match="humans"):
        extractor(obs)


def test_multi_input_policy_gives_every_network_its_own_graph():
    policy = MultiInputPolicy(crowd_space(N), spaces.Box(-1, 1, (2,)), lambda _: 1e-3, net_arch=[16])
    extractors = [
        policy.actor.features_extractor,
        *policy.critic.extractors,
        *policy.critic_target.extractors,
    ]
    assert all(isinstance(e, RelationalGraphExtractor) for e in extractors)
    pointers = [p.data_ptr() for e in extractors for p in e.parameters()]
    assert len(pointers) == len(set(pointers)), "a graph parameter is shared between networks"
    # each critic's optimizer trains its own graphs, the actor's optimizer the actor's graph
    critic_params = {id(p) for g in policy.critic.optimizer.param_groups for p in g["params"]}
    assert all(id(p) in critic_params for e in policy.critic.extractors for p in e.parameters())
    actor_params = {id(p) for g in policy.actor.optimizer.param_groups for p in g["params"]}
    assert all(id(p) in actor_params for p in policy.actor.features_extractor.parameters())
