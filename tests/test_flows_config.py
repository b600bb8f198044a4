"""The administrator's configuration (types, precedence, round trip) and the score registries."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from crowds import TINY, crowd_states

from sb3_crowdswitch import FlowAdministrator, FlowEnsemble
from sb3_crowdswitch.flows import (
    NORMALIZATIONS,
    SCORE_MODES,
    AdministratorConfig,
    administrator_config,
    load_administrator,
    normalization,
    score_mode,
)
from sb3_crowdswitch.flows.files import DamagedFileError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def adm() -> FlowAdministrator:
    return FlowAdministrator(**TINY).fit(crowd_states(300, seed=1))


def test_setting_then_options_then_configure():
    local = administrator_config("local", false_alarm=0.08, depth=3, seed=5)
    assert local.setting == "local" and local.network.sensing_radius == 4.0  # from the setting
    assert (local.decision.false_alarm, local.network.depth, local.training.seed) == (0.08, 3, 5)
    assert administrator_config("local", sensing_radius=None).network.sensing_radius is None
    # the flat options rebuild the same configuration, and an administrator reads them as attributes
    assert administrator_config(**local.to_hparams()) == local
    adm = FlowAdministrator(local)
    assert adm.get_hparams() == local.to_hparams() and adm.depth == 3 and adm.min_dwell == 4
    assert FlowAdministrator("local", false_alarm=0.08, depth=3, seed=5).config == local


def test_values_are_typed_and_checked():
    cfg = administrator_config(depth=np.int64(3), scale_clamp=2, empty_score=np.float64(1.0))
    assert type(cfg.network.depth) is int and type(cfg.network.scale_clamp) is float
    with pytest.raises(TypeError, match="depth must be int"):
        administrator_config(depth="3")
    with pytest.raises(TypeError, match="min_dwell must be int"):
        administrator_config(min_dwell=1.5)
    with pytest.raises(TypeError, match="share_conditioner must be bool"):
        administrator_config(share_conditioner=1)
    with pytest.raises(ValueError, match="unknown administrator option"):
        administrator_config(dpeth=3)
    with pytest.raises(ValueError, match="unknown setting"):
        administrator_config("nope")
    with pytest.raises(ValueError, match="exit_false_alarm"):
        administrator_config(false_alarm=0.2, exit_false_alarm=0.1)
    with pytest.raises(TypeError, match="setting name or an AdministratorConfig"):
        FlowAdministrator(3)


def test_configuration_is_frozen(adm):
    with pytest.raises(dataclasses.FrozenInstanceError):
        adm.config.decision.min_dwell = 3
    with pytest.raises(AttributeError, match="configure"):
        adm.min_dwell = 3
    with pytest.raises(AttributeError, match="no attribute"):
        adm.no_such_option  # noqa: B018
    stricter = adm.configure(false_alarm=0.01)
    assert stricter.threshold >= adm.threshold and adm.false_alarm == 0.05
    assert stricter.config.network is adm.config.network and stricter.flow is adm.flow


def test_a_registered_normalisation_is_a_decision_option(adm):
    @normalization("midrange")
    def midrange(total, peak, count, stats):
        return (total / count + peak) / 2

    try:
        obs = crowd_states(20, seed=3)
        judged = adm.configure(normalize="midrange")
        expected = (
            adm.configure(normalize="node").score(obs) + adm.configure(normalize="max").score(obs)
        ) / 2
        np.testing.assert_allclose(judged.score(obs), expected, rtol=1e-12)
        assert math.isfinite(judged.threshold) and judged.threshold != adm.threshold
    finally:
        del NORMALIZATIONS["midrange"]
    with pytest.raises(ValueError, match="normalize must be one of"):
        adm.configure(normalize="midrange")
    with pytest.raises(ValueError, match="already registered"):
        normalization("max")(lambda *args: args[0])


def test_a_registered_score_mode_is_fitted_saved_and_loaded(tmp_path):
    @score_mode("log_det", observation_units=True)
    def log_det_term(latent, log_det):
        return -log_det

    try:
        data, obs = crowd_states(200, seed=2), crowd_states(10, seed=6)
        adm = FlowAdministrator(**TINY, score_mode="log_det", normalize="sum").fit(data)
        latent = adm.configure(score_mode="latent").score(obs)
        nll = adm.configure(score_mode="nll").score(obs)
        np.testing.assert_allclose(adm.score(obs), nll - latent, rtol=1e-4, atol=1e-4)
        adm.save(tmp_path / "adm.pt")
        loaded = load_administrator(tmp_path / "adm.pt")
        np.testing.assert_array_equal(loaded.score(obs), adm.score(obs))
    finally:
        del SCORE_MODES["log_det"]
    # without the mode the file names, it is refused by name
    with pytest.raises(DamagedFileError, match="damaged FlowAdministrator file: score_mode"):
        load_administrator(tmp_path / "adm.pt")


def test_the_file_reader_tells_kinds_apart_by_their_format_entry(adm, tmp_path):
    adm.save(tmp_path / "one.pt")
    blob = torch.load(tmp_path / "one.pt", weights_only=True)
    blob["format"] = "sb3_crowdswitch.FlowEnsemble"  # a single flow's content under the ensemble's name
    torch.save(blob, tmp_path / "renamed.pt")
    with pytest.raises(ValueError, match="has file version 3, this code reads 2"):
        load_administrator(tmp_path / "renamed.pt")
    torch.save({"format": "something.Else", "version": 3}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a FlowAdministrator or FlowEnsemble file"):
        load_administrator(tmp_path / "other.pt")


def test_ensemble_members_share_one_configuration():
    ensemble = FlowEnsemble(2, seed=7, setting=administrator_config("local", **TINY))
    assert [flow.training.seed for flow in ensemble.flows] == [7, 8]
    assert ensemble.flows[0].config.replace(seed=8) == ensemble.flows[1].config
    assert ensemble.get_hparams()["sensing_radius"] == 4.0 and isinstance(
        ensemble.flows[0].config, AdministratorConfig
    )


def test_every_recipe_setting_is_a_valid_configuration():
    from pathlib import Path

    import yaml

    from sb3_crowdswitch.flows import make_administrator

    recipe = yaml.safe_load((Path(__file__).parents[1] / "zoo" / "hyperparams" / "flow.yml").read_text())
    for entry in recipe.values():
        for name, setting in entry["settings"].items():
            admin = make_administrator(**{**entry.get("network", {}), **setting})
            assert admin.setting == setting["setting"] and admin.network.depth == entry["network"]["depth"], (
                name
            )
