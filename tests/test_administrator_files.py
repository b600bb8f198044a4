"""Administrator files: checksum, schema checks, damaged files refused by name, single-byte flips."""

import math

import numpy as np
import pytest
import torch
from crowds import TINY, crowd_states

from sb3_crowdswitch import FlowAdministrator, FlowEnsemble
from sb3_crowdswitch.flows import load_administrator
from sb3_crowdswitch.flows.files import CHECKSUM_KEY, content_digest, write_blob

torch.set_num_threads(1)

PROBE = crowd_states(40, seed=21)


@pytest.fixture(scope="module")
def adm() -> FlowAdministrator:
    return FlowAdministrator(**TINY).fit(crowd_states(200, seed=3))


def _nan_weight(blob):
    key = next(k for k, v in blob["state_dict"].items() if v.is_floating_point())
    blob["state_dict"][key] = blob["state_dict"][key].clone()
    blob["state_dict"][key].view(-1)[0] = math.nan


def _extra_coupling(blob):
    blob["hparams"]["depth"] = 2


DAMAGE = {
    "zero std": (lambda b: b.__setitem__("std", [0.0] + b["std"][1:]), "std must be positive"),
    "negative std": (lambda b: b.__setitem__("std", [-1.0] + b["std"][1:]), "std must be positive"),
    "NaN std": (lambda b: b.__setitem__("std", [math.nan] + b["std"][1:]), r"std\[0\] must be a finite"),
    "short mean": (lambda b: b.__setitem__("mean", b["mean"][:-1]), "mean must be 4 numbers"),
    "NaN weight": (_nan_weight, "non-finite"),
    "calibration entry": (
        lambda b: b["calibration"]["val"].__setitem__("count", "many"),
        r"calibration\['val'\]\['count'\] must be a 1-D float64 tensor",
    ),
    "calibration split": (lambda b: b["calibration"].pop("val"), "'train' and 'val'"),
    "calibration lengths": (
        lambda b: b["calibration"]["train"].__setitem__("nll", torch.zeros(3, dtype=torch.float64)),
        "equal, non-zero length",
    ),
    "node stats": (lambda b: b["node_stats"].__setitem__("nll", [0.0, -1.0]), "spread must be positive"),
    "threshold": (lambda b: b.__setitem__("threshold", math.nan), "threshold must be a finite"),
    "hysteresis": (
        lambda b: b.__setitem__("exit_threshold", b["threshold"] + 1),
        "exit_threshold must be <=",
    ),
    "architecture": (_extra_coupling, "couplings for depth 2"),
    "missing entry": (lambda b: b.pop("mean"), "missing entry 'mean'"),
    "hparams": (lambda b: b["hparams"].__setitem__("features", "polar"), "features must be one of"),
}


@pytest.mark.parametrize("name", sorted(DAMAGE))
def test_damaged_files_are_refused_by_name_with_what_is_wrong(adm, tmp_path, name):
    edit, message = DAMAGE[name]
    blob = adm.to_blob()
    edit(blob)
    path = tmp_path / f"{name.replace(' ', '_')}.pt"
    write_blob(blob, path)  # a valid checksum: the schema check must catch it
    with pytest.raises(ValueError, match=message) as err:
        FlowAdministrator.load(path)
    assert str(path) in str(err.value) and "damaged FlowAdministrator file" in str(err.value)


def test_content_that_does_not_match_its_checksum_is_refused(adm, tmp_path):
    path = tmp_path / "flow.pt"
    adm.save(path)
    blob = torch.load(path, weights_only=True)
    assert blob[CHECKSUM_KEY] == content_digest({k: v for k, v in blob.items() if k != CHECKSUM_KEY})
    blob["threshold"] = blob["threshold"] + 1e-9  # a plausible value, only the checksum can tell
    torch.save(blob, path)
    with pytest.raises(ValueError, match="does not match its checksum"):
        FlowAdministrator.load(path)


def test_a_pickled_payload_runs_no_code(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    path = tmp_path / "evil.pt"
    torch.save({"format": "sb3_crowdswitch.FlowAdministrator", "version": 3, "x": Payload()}, path)
    with pytest.raises(ValueError, match="not a readable FlowAdministrator"):
        FlowAdministrator.load(path)
    assert not marker.exists()


def flip_positions(size: int, count: int, seed: int = 0) -> np.ndarray:
    """``count`` distinct byte offsets spread over a file of ``size`` bytes (header, payload and tail)."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(size, size=min(count, size), replace=False))


def flip_outcomes(admin, load, path, probe, count=150, seed=0) -> dict[str, int]:
    """Save ``admin``, flip one byte at ``count`` offsets (one at a time) and load each damaged copy:
    counts of ``refused`` (ValueError), ``identical`` (loaded, same scores) and ``changed`` (loaded, other
    scores: must be 0)."""
    admin.save(path)
    data = path.read_bytes()
    expected = admin.score(probe)
    outcome = {"refused": 0, "identical": 0, "changed": 0}
    for k, offset in enumerate(flip_positions(len(data), count, seed)):
        damaged = bytearray(data)
        damaged[offset] ^= 1 << (k % 8)
        flipped = path.with_name(f"flip{k}{path.suffix}")
        flipped.write_bytes(bytes(damaged))
        try:
            loaded = load(flipped)
        except ValueError:
            outcome["refused"] += 1
            continue
        same = np.array_equal(loaded.score(probe), expected, equal_nan=True)
        same &= (loaded.threshold, loaded.exit_threshold) == (admin.threshold, admin.exit_threshold)
        outcome["identical" if same else "changed"] += 1
    return outcome


def test_150_single_byte_flips_are_refused_or_change_nothing(adm, tmp_path):
    outcome = flip_outcomes(adm, FlowAdministrator.load, tmp_path / "flow.pt", PROBE)
    assert outcome["changed"] == 0 and sum(outcome.values()) == 150
    assert outcome["refused"] > 100  # nearly every byte of the file is content the checksum covers


def test_damaged_ensemble_member_is_named(tmp_path):
    ensemble = FlowEnsemble(2, **TINY).fit(crowd_states(120, seed=5))
    path = tmp_path / "ensemble.pt"
    ensemble.save(path)
    blob = torch.load(path, weights_only=True)
    del blob[CHECKSUM_KEY]
    blob["flows"][1]["std"] = [0.0] * 4
    write_blob(blob, path)
    with pytest.raises(ValueError, match=r"member 1.*std must be positive"):
        load_administrator(path)
    blob["flows"][1]["std"] = blob["flows"][0]["std"]
    blob["calibration"][0]["count"] = torch.full_like(blob["calibration"][0]["count"], -1.0)
    write_blob(blob, path)
    with pytest.raises(ValueError, match=r"damaged FlowEnsemble file: calibration\[0\]\['count'\]"):
        load_administrator(path)
