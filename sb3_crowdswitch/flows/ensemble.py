"""FlowEnsemble: several flow administrators fitted with different seeds, scoring together."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_crowdswitch.flows.administrator import FlowAdministrator, held_out_split, quantile_thresholds
from sb3_crowdswitch.flows.data import dataset_states
from sb3_crowdswitch.flows.files import calibration_sums, finite_number, read_blob, require, write_blob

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
    :param administrator_kwargs: :class:`FlowAdministrator` arguments shared by the members (``setting``,
        network and training options, decision options).
    """

    def __init__(
        self,
        members: int = 3,
        *,
        calibration_fraction: float = 0.25,
        seed: int = 0,
        **administrator_kwargs: Any,
    ) -> None:
        if int(members) < 2:
            raise ValueError(f"an ensemble needs members >= 2, got {members}")
        if not 0.0 < calibration_fraction < 1.0:
            raise ValueError(f"calibration_fraction must be in (0, 1), got {calibration_fraction}")
        self.members = int(members)
        self.calibration_fraction = float(calibration_fraction)
        self.seed = int(seed)
        self.administrator_kwargs = dict(administrator_kwargs)
        self.flows = [
            FlowAdministrator(**administrator_kwargs, seed=self.seed + k) for k in range(self.members)
        ]
        self.calibration_: list[dict[str, np.ndarray]] = []  # per member: sums of the held-out states
        self.threshold = float("nan")
        self.exit_threshold = float("nan")

    # the decision options are the members' (they share them)
    @property
    def min_dwell(self) -> int:
        return self.flows[0].min_dwell

    @property
    def false_alarm(self) -> float:
        return self.flows[0].false_alarm

    @property
    def exit_false_alarm(self) -> float | None:
        return self.flows[0].exit_false_alarm

    @property
    def fitted(self) -> bool:
        return bool(self.calibration_)

    def get_hparams(self) -> dict[str, Any]:
        """Constructor arguments that rebuild this ensemble (saved with it)."""
        shared = {k: v for k, v in self.flows[0].get_hparams().items() if k != "seed"}
        return {
            "members": self.members,
            "calibration_fraction": self.calibration_fraction,
            "seed": self.seed,
            **shared,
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
        self.calibration_ = [flow._state_sums({"humans": humans, "mask": mask}) for flow in self.flows]
        self._set_thresholds()
        return self

    def _set_thresholds(self) -> None:
        scores = np.mean(
            [
                f._normalised(sums, f.score_mode, f.normalize)
                for f, sums in zip(self.flows, self.calibration_, strict=True)
            ],
            axis=0,
        )
        if self.flows[0].threshold_mode == "mean":
            self.threshold = self.exit_threshold = float(np.mean(scores[np.isfinite(scores)]))
            return
        self.threshold, self.exit_threshold = quantile_thresholds(
            scores, self.false_alarm, self.exit_false_alarm
        )

    def configure(self, **settings: Any) -> FlowEnsemble:
        """A copy with other decision settings for every member (see :meth:`FlowAdministrator.configure`),
        its thresholds recomputed from the stored calibration scores; the flows are shared."""
        new = copy.copy(self)
        new.flows = [flow.configure(**settings) for flow in self.flows]
        if new.fitted:
            new._set_thresholds()
        return new

    def score(self, observation):
        """The members' mean score (higher = less familiar); same input and output as
        :meth:`FlowAdministrator.score` (a NaN or infinite member score carries through)."""
        if not self.fitted:
            raise RuntimeError("the ensemble is not fitted")
        scores = np.mean([np.asarray(flow.score(observation)) for flow in self.flows], axis=0)
        return np.float64(scores) if np.ndim(scores) == 0 else scores

    def save(self, path: str | Path) -> None:
        """Write every member, the calibration scores and the thresholds to one file (reload with :meth:`load`)."""
        if not self.fitted:
            raise RuntimeError("fit the ensemble before saving it")
        blob = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "hparams": {
                "members": self.members,
                "calibration_fraction": self.calibration_fraction,
                "seed": self.seed,
            },
            "administrator_kwargs": self.administrator_kwargs,
            "flows": [flow.to_blob() for flow in self.flows],
            "calibration": [
                {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in sums.items()}
                for sums in self.calibration_
            ],
            "threshold": self.threshold,
            "exit_threshold": self.exit_threshold,
        }
        write_blob(blob, path)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> FlowEnsemble:
        """Load an ensemble written by :meth:`save`.

        :raises FileNotFoundError: no file at ``path``.
        :raises ValueError: the file is corrupted or is not a FlowEnsemble file.
        """
        blob = read_blob(path, FILE_FORMAT, FILE_VERSION, device)
        try:
            require(isinstance(blob["hparams"], dict), "hparams must be a dict")
            require(isinstance(blob["administrator_kwargs"], dict), "administrator_kwargs must be a dict")
            ensemble = cls(**blob["hparams"], **blob["administrator_kwargs"])
            flows, calibration = blob["flows"], blob["calibration"]
            require(
                isinstance(flows, list) and isinstance(calibration, list),
                "flows and calibration must be lists",
            )
            if len(flows) != ensemble.members or len(calibration) != ensemble.members:
                raise ValueError(f"{len(flows)} member flows for {ensemble.members} members")
            ensemble.flows = [
                FlowAdministrator.from_blob(member, f"{path} (member {k})", device)
                for k, member in enumerate(flows)
            ]
            ensemble.calibration_ = [
                calibration_sums(sums, f"calibration[{k}]") for k, sums in enumerate(calibration)
            ]
            ensemble.threshold = finite_number(blob["threshold"], "threshold")
            ensemble.exit_threshold = finite_number(blob["exit_threshold"], "exit_threshold")
            require(ensemble.exit_threshold <= ensemble.threshold, "exit_threshold must be <= threshold")
        except (KeyError, TypeError, RuntimeError, ValueError) as err:
            if "damaged FlowAdministrator" in str(err):  # a member's error already names the file
                raise
            what = f"missing entry {err}" if isinstance(err, KeyError) else str(err)
            raise ValueError(f"{str(path)!r} is a damaged FlowEnsemble file: {what}") from err
        return ensemble

    def __repr__(self) -> str:
        state = f"threshold={self.threshold:.4g}" if self.fitted else "unfitted"
        return f"FlowEnsemble(members={self.members}, setting={self.flows[0].setting!r}, {state})"


def load_administrator(path: str | Path, device: str = "cpu") -> FlowAdministrator | FlowEnsemble:
    """A :class:`FlowAdministrator` or :class:`FlowEnsemble` file, whichever ``path`` holds.

    :raises FileNotFoundError: no file at ``path``.
    :raises ValueError: the file is neither, or damaged.
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"no administrator file at {str(path)!r}")
    try:
        return FlowEnsemble.load(path, device)
    except ValueError as err:
        if "is not a" not in str(err):  # a damaged ensemble file: say so
            raise
    return FlowAdministrator.load(path, device)  # its errors name what the file is not


def make_administrator(members: int = 1, **kwargs: Any) -> FlowAdministrator | FlowEnsemble:
    """An unfitted administrator from recipe arguments: one flow, or an ensemble when ``members > 1``."""
    if members == 1:
        kwargs.pop("calibration_fraction", None)
        return FlowAdministrator(**kwargs)
    seed = kwargs.pop("seed", 0)
    return FlowEnsemble(members, seed=seed, **kwargs)
