"""FlowEnsemble: several flow administrators fitted with different seeds, scoring together; and the one reader
of administrator files, which tells the two kinds apart by their ``format`` entry."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_crowdswitch.flows import administrator as single
from sb3_crowdswitch.flows.administrator import FlowAdministrator, administrator_config
from sb3_crowdswitch.flows.calibration import decision_thresholds, held_out_split
from sb3_crowdswitch.flows.config import AdministratorConfig, DecisionConfig, NetworkConfig
from sb3_crowdswitch.flows.data import dataset_states
from sb3_crowdswitch.flows.files import (
    DamagedFileError,
    calibration_sums,
    damaged,
    finite_number,
    read_blob,
    require,
    write_blob,
)

FILE_FORMAT = "sb3_crowdswitch.FlowEnsemble"
FILE_VERSION = 2  # 2: a content checksum


class FlowEnsemble:
    """
    ``members`` :class:`FlowAdministrator` s that differ only in their seed; a state's score is the mean of
    their scores, thresholded at a split-conformal quantile of held-out states that no member was fitted on.

    A sparse switch is only as good as the flow behind it, and a single flow's fit moves its decisions: with
    the ``local`` setting one seed's circle-crossing success ranges over about 3 points (docs/shield.md).
    Averaging the members' scores averages out each fit's idiosyncratic low-density regions -- the usual
    ensemble remedy for likelihood-based out-of-distribution scores.

    It is an administrator like any other (``score``, ``threshold``, ``exit_threshold``, ``min_dwell``) for
    :class:`~sb3_crowdswitch.SwitchingShield` and :class:`~sb3_crowdswitch.SwitchingPolicy`; it costs
    ``members`` flow evaluations per decision.

    :param members: number of flows (>= 2).
    :param calibration_fraction: share of the episodes (of the states, without episode ids) held out from
        every member to set the thresholds.
    :param seed: seed of the calibration split; member ``k`` is fitted with seed ``seed + k``.
    :param device: torch device of the members.
    :param options: the members' shared ``setting`` (a name or an
        :class:`~sb3_crowdswitch.flows.config.AdministratorConfig`) and options on top of it, as for
        :class:`FlowAdministrator`.
    """

    def __init__(
        self,
        members: int = 3,
        *,
        calibration_fraction: float = 0.25,
        seed: int = 0,
        device: str = "cpu",
        **options: Any,
    ) -> None:
        if int(members) < 2:
            raise ValueError(f"an ensemble needs members >= 2, got {members}")
        setting = options.pop("setting", "calibrated")
        if isinstance(setting, AdministratorConfig):
            shared = setting.replace(**options)
        else:
            shared = administrator_config(setting, **options)
        flows = [
            FlowAdministrator(shared.replace(seed=int(seed) + k), device=device) for k in range(int(members))
        ]
        self._assemble(flows, calibration_fraction, seed)

    def _assemble(self, flows: list[FlowAdministrator], calibration_fraction: float, seed: int) -> None:
        if not 0.0 < calibration_fraction < 1.0:
            raise ValueError(f"calibration_fraction must be in (0, 1), got {calibration_fraction}")
        if len({(flow.network, flow.decision) for flow in flows}) != 1:
            raise ValueError("the members' network or decision options differ (only their seeds may)")
        self.flows = flows
        self.members = len(flows)
        self.calibration_fraction = float(calibration_fraction)
        self.seed = int(seed)
        self.calibration_: list[dict[str, np.ndarray]] = []  # per member: sums of the held-out states
        self.threshold = float("nan")
        self.exit_threshold = float("nan")

    # the network and decision options are the members' (they share them)
    @property
    def decision(self) -> DecisionConfig:
        return self.flows[0].decision

    @property
    def network(self) -> NetworkConfig:
        return self.flows[0].network

    @property
    def setting(self) -> str:
        return self.flows[0].setting

    @property
    def min_dwell(self) -> int:
        return self.decision.min_dwell

    @property
    def false_alarm(self) -> float:
        return self.decision.false_alarm

    @property
    def exit_false_alarm(self) -> float | None:
        return self.decision.exit_false_alarm

    @property
    def fitted(self) -> bool:
        return bool(self.calibration_)

    def _shared_options(self) -> dict[str, Any]:
        """The members' flat options, less the seed that tells them apart."""
        return {k: v for k, v in self.flows[0].get_hparams().items() if k != "seed"}

    def get_hparams(self) -> dict[str, Any]:
        """Options that rebuild this ensemble (``FlowEnsemble(**hparams)``; saved with it)."""
        return {
            "members": self.members,
            "calibration_fraction": self.calibration_fraction,
            "seed": self.seed,
            **self._shared_options(),
        }

    def fit(self, data, progress_bar: bool = False) -> FlowEnsemble:
        """Fit every member on the same states, less a held-out calibration split, then set the thresholds.

        :param data: as :meth:`FlowAdministrator.fit`.
        :param progress_bar: each member's epoch bar.
        :return: self
        """
        humans, mask, groups = dataset_states(data)
        if len(humans) < 4:
            raise ValueError(
                f"need at least 4 crowd states to fit and calibrate an ensemble, got {len(humans)}"
            )
        kept, held = held_out_split(len(humans), groups, self.calibration_fraction, self.seed)
        fit_part = {"humans": humans[kept], "mask": mask[kept]}
        member_groups = groups[kept] if groups is not None else None
        for flow in self.flows:
            flow.fit(fit_part, progress_bar=progress_bar, groups=member_groups)
        self.calibrate({"humans": humans[held], "mask": mask[held]})
        return self

    def calibrate(self, data) -> FlowEnsemble:
        """Set the thresholds from familiar states no member was fitted on (split conformal).

        :param data: a Minari dataset, stacked observations or a list of observations of familiar states.
        :return: self
        """
        humans, mask, _ = dataset_states(data)  # read once, for every member
        self.calibration_ = [flow.state_sums({"humans": humans, "mask": mask}) for flow in self.flows]
        self._set_thresholds()
        return self

    def _set_thresholds(self) -> None:
        scores = np.mean(
            [flow.scores_of(sums) for flow, sums in zip(self.flows, self.calibration_, strict=True)], axis=0
        )
        self.threshold, self.exit_threshold = decision_thresholds(self.decision, scores)

    def configure(self, **values: Any) -> FlowEnsemble:
        """A copy with other decision options for every member (see :meth:`FlowAdministrator.configure`),
        its thresholds recomputed from the stored calibration scores; the flows are shared."""
        new = copy.copy(self)
        new.flows = [flow.configure(**values) for flow in self.flows]
        if new.fitted:
            new._set_thresholds()
        return new

    def score(self, observation):
        """The members' mean score (higher = less familiar); same input and output as
        :meth:`FlowAdministrator.score` (a NaN or infinite member score carries through)."""
        if not self.fitted:
            raise RuntimeError("the ensemble is not fitted")
        crowd = self.flows[0].read(observation)  # the members share what they read of it
        scores = np.mean([np.asarray(flow.score_input(crowd)) for flow in self.flows], axis=0)
        return np.float64(scores) if np.ndim(scores) == 0 else scores

    # ------------------------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write every member, the calibration scores and the thresholds to one file (reload with :meth:`load`
        or :func:`load_administrator`)."""
        write_blob(self.to_blob(), path)

    def to_blob(self) -> dict[str, Any]:
        """Everything :meth:`save` writes (``weights_only`` safe)."""
        if not self.fitted:
            raise RuntimeError("fit the ensemble before saving it")
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "hparams": {
                "members": self.members,
                "calibration_fraction": self.calibration_fraction,
                "seed": self.seed,
            },
            "administrator_kwargs": self._shared_options(),
            "flows": [flow.to_blob() for flow in self.flows],
            "calibration": [
                {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in sums.items()}
                for sums in self.calibration_
            ],
            "threshold": self.threshold,
            "exit_threshold": self.exit_threshold,
        }

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> FlowEnsemble:
        """Load an ensemble written by :meth:`save`.

        :raises FileNotFoundError: no file at ``path``.
        :raises ValueError: the file is corrupted or is not a FlowEnsemble file.
        """
        return cls.from_blob(read_blob(path, {FILE_FORMAT: FILE_VERSION}, device), str(path), device)

    @classmethod
    def from_blob(cls, blob: dict[str, Any], source: str = "blob", device: str = "cpu") -> FlowEnsemble:
        """Rebuild an ensemble from :meth:`to_blob`'s dict after checking its schema (each member's with
        :meth:`FlowAdministrator.from_blob`); ``source`` names it in errors.

        :raises ValueError: ``"'<source>' is a damaged FlowEnsemble file: <what is wrong>"``, or a member's
            :meth:`FlowAdministrator.from_blob` error.
        """
        try:
            hparams = blob["hparams"]
            require(isinstance(hparams, dict), "hparams must be a dict")
            # the members' own entries hold their options; this one is kept for the file's readers
            require(isinstance(blob["administrator_kwargs"], dict), "administrator_kwargs must be a dict")
            members = hparams["members"]
            require(
                isinstance(members, int) and members >= 2, f"members must be an int >= 2, got {members!r}"
            )
            flows, calibration = blob["flows"], blob["calibration"]
            require(
                isinstance(flows, list) and isinstance(calibration, list),
                "flows and calibration must be lists",
            )
            if len(flows) != members or len(calibration) != members:
                raise ValueError(f"{len(flows)} member flows for {members} members")
            ensemble = cls.__new__(cls)
            ensemble._assemble(
                [
                    FlowAdministrator.from_blob(member, f"{source} (member {k})", device)
                    for k, member in enumerate(flows)
                ],
                finite_number(hparams["calibration_fraction"], "calibration_fraction"),
                hparams["seed"],
            )
            ensemble.calibration_ = [
                calibration_sums(sums, f"calibration[{k}]") for k, sums in enumerate(calibration)
            ]
            ensemble.threshold = finite_number(blob["threshold"], "threshold")
            ensemble.exit_threshold = finite_number(blob["exit_threshold"], "exit_threshold")
            require(ensemble.exit_threshold <= ensemble.threshold, "exit_threshold must be <= threshold")
        except DamagedFileError:  # a member's error already names the file
            raise
        except (KeyError, TypeError, RuntimeError, ValueError) as err:
            raise damaged(source, "FlowEnsemble", err) from err
        return ensemble

    def __repr__(self) -> str:
        state = f"threshold={self.threshold:.4g}" if self.fitted else "unfitted"
        return f"FlowEnsemble(members={self.members}, setting={self.setting!r}, {state})"


#: file format -> (the version this code reads, the reader of its blob)
READERS = {
    single.FILE_FORMAT: (single.FILE_VERSION, FlowAdministrator.from_blob),
    FILE_FORMAT: (FILE_VERSION, FlowEnsemble.from_blob),
}


def load_administrator(path: str | Path, device: str = "cpu") -> FlowAdministrator | FlowEnsemble:
    """A :class:`FlowAdministrator` or :class:`FlowEnsemble` file, whichever ``path`` holds (told apart by
    the file's ``format`` entry).

    :raises FileNotFoundError: no file at ``path``.
    :raises ValueError: the file is neither, of another version, or damaged.
    """
    versions = {name: version for name, (version, _) in READERS.items()}
    blob = read_blob(path, versions, device, "FlowAdministrator or FlowEnsemble")
    return READERS[blob["format"]][1](blob, str(path), device)


def make_administrator(members: int = 1, **options: Any) -> FlowAdministrator | FlowEnsemble:
    """An unfitted administrator from recipe options (flat names, e.g. a ``zoo/hyperparams/flow.yml`` entry):
    one flow, or an ensemble when ``members > 1`` (``calibration_fraction`` is the ensemble's; a single flow
    ignores it)."""
    if members == 1:
        options.pop("calibration_fraction", None)
        return FlowAdministrator(**options)
    return FlowEnsemble(members, **options)
