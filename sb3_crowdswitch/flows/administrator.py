"""FlowAdministrator: the paper's switching administrator, a graph normalizing flow scoring crowd familiarity."""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_crowdswitch.flows.calibration import (
    calibration_split,
    decision_thresholds,
    held_out_split,
    node_stats,
)
from sb3_crowdswitch.flows.config import (
    DECISION_FIELDS,
    AdministratorConfig,
    Configured,
)
from sb3_crowdswitch.flows.data import (
    FEATURE_MAPS,
    CrowdInput,
    crowd_arrays,
    dataset_states,
    graph_nodes,
    network_input,
    node_features,
    obstacle_distances,
)
from sb3_crowdswitch.flows.files import (
    check_architecture,
    check_state_dict,
    damaged,
    fitted_state_blob,
    read_blob,
    require,
    restore_fitted_state,
    write_blob,
)
from sb3_crowdswitch.flows.flow import GraphFlow
from sb3_crowdswitch.flows.graph import crowd_graph
from sb3_crowdswitch.flows.scores import (
    SCORE_MODES,
    CrowdTerms,
    NodeStats,
    combined,
    crowd_sums,
    empty_terms,
    mode_sums,
    normalised,
    sums_and_peaks,
)
from sb3_crowdswitch.flows.training import fit_states, standardisation, train_flow
from sb3_crowdswitch.tracing import ShapeTraces, inference_mode

FILE_FORMAT = "sb3_crowdswitch.FlowAdministrator"
FILE_VERSION = 3  # 3: a content checksum; 2: per-graph maxima of the node terms with the calibration scores

#: the named settings: option values on top of the field defaults of sb3_crowdswitch.flows.config (a literal:
#: the docs build reads it without importing the package)
SETTINGS: dict[str, dict[str, Any]] = {
    # eq. 10 summed over pedestrians, threshold = mean training score, memoryless switch (eq. 9)
    "paper": {
        "score_mode": "latent",
        "normalize": "sum",
        "threshold_mode": "mean",
        "false_alarm": 0.05,
        "exit_false_alarm": None,
        "min_dwell": 1,
    },
    # the full likelihood (well posed without an encoder, and the better detector on circle vs square
    # crossing), made comparable across crowd sizes, a held-out quantile for a 5 % false-alarm rate,
    # hysteresis (leave the fallback below the 80th percentile) and a 1 s minimum stay on the fallback
    "calibrated": {
        "score_mode": "nll",
        "normalize": "zstat",
        "threshold_mode": "quantile",
        "false_alarm": 0.05,
        "exit_false_alarm": 0.2,
        "min_dwell": 4,
    },
    # a local judge: only pedestrians within 4 m of the robot are nodes (a sensor's range; the crowd beyond
    # it cannot make the robot collide within the fallback's reaction time), and the state is as unfamiliar
    # as its least familiar pedestrian (max of the per-node NLL, which the GATv2 couplings condition on the
    # others); a sparser switch that stays safe (docs/shield.md has the study that chose it)
    "local": {
        "score_mode": "nll",
        "normalize": "max",
        "threshold_mode": "quantile",
        "false_alarm": 0.1,
        "exit_false_alarm": 0.3,
        "min_dwell": 4,
        "sensing_radius": 4.0,
    },
}


def administrator_config(setting: str = "calibrated", **options: Any) -> AdministratorConfig:
    """The configuration of named ``setting`` with ``options`` (flat option names) on top; the precedence of
    every source of a value is documented in :mod:`sb3_crowdswitch.flows.config`.

    :raises ValueError: an unknown setting or option, or a value out of range.
    :raises TypeError: a value of the wrong type.
    """
    if setting not in SETTINGS:
        raise ValueError(f"unknown setting {setting!r}; known: {sorted(SETTINGS)}")
    return AdministratorConfig.from_values(setting, {**SETTINGS[setting], **options})


#: the NetworkConfig fields every coupling of the flow takes (GATv2AffineCoupling's settings)
_COUPLING_SETTINGS = ("hidden", "heads", "conv_layers", "scale_clamp", "share_conditioner")


def _padding(valid: torch.Tensor) -> torch.Tensor | None:
    """The dense flow's ``graph`` for crowds with validity ``valid``: None when every node is valid (masking
    nothing changes no value, and None spares every coupling its masking ops), else ``valid``. Decided here,
    outside the flow, because a traced flow must not branch on its data."""
    return None if bool(valid.all()) else valid


class FlowAdministrator(Configured):
    """
    Switching administrator of Matsumoto et al. (Sec. IV.B-C): a graph normalizing flow over the pedestrians
    of a crowd state; the higher :meth:`score`, the less familiar the state, and a shield hands control to the
    rule-based fallback when it exceeds :attr:`threshold`.

    Nodes are the pedestrians of the observation (within ``sensing_radius`` when set) of a fully connected
    graph; their features are a fixed bijection of each one's robot-frame position and velocity, standardised
    by the training data's statistics (no learned encoder: one trained jointly with the flow can shrink its
    features for free and collapse the likelihood, flows_shields.md, section 2). The flow is ``depth`` blocks
    of RealNVP affine couplings (eqs. 7-8) whose scale and shift are GATv2 nets over the pedestrian graph,
    with a standard normal prior per node; the score is invariant to the order of pedestrians.

    The score is a registered score mode's per-pedestrian term combined by a registered normalisation
    (:mod:`sb3_crowdswitch.flows.scores`). An empty crowd scores ``empty_score`` (default ``-inf``: familiar,
    so the learned policy keeps control when nobody is around). A state with a non-finite pedestrian feature
    scores NaN (shields fail safe); a finite one so extreme that the flow overflows scores ``+inf``. The
    training crowds had no static obstacles: a state with a real obstacle edge within ``sensing_radius``
    (anywhere, without one) scores at least ``obstacle_score`` (default ``+inf``); a non-finite edge scores NaN.

    Thresholds, set by :meth:`fit`: the mean of the training scores (the paper; it flags about half of familiar
    states) or the split-conformal ``1 - false_alarm`` quantile of the held-out scores. ``exit_threshold`` and
    ``min_dwell`` are the hysteresis defaults shields take from the administrator.

    The options are those of :class:`~sb3_crowdswitch.flows.config.NetworkConfig`,
    :class:`~sb3_crowdswitch.flows.config.TrainingConfig` and
    :class:`~sb3_crowdswitch.flows.config.DecisionConfig`, held in :attr:`config`; each also reads as an
    attribute (``admin.min_dwell`` is ``admin.config.decision.min_dwell``).

    :param setting: a named setting of :data:`SETTINGS` (``"calibrated"``, the default, ``"paper"`` or
        ``"local"``), or a whole :class:`~sb3_crowdswitch.flows.config.AdministratorConfig`.
    :param device: torch device.
    :param options: option values on top of the setting's, by their flat names (``depth=3``,
        ``false_alarm=0.1``, ``sensing_radius=None``, ...).
    """

    def __init__(
        self, setting: str | AdministratorConfig = "calibrated", *, device: str = "cpu", **options: Any
    ) -> None:
        if isinstance(setting, AdministratorConfig):
            config = setting.replace(**options)
        elif isinstance(setting, str):
            config = administrator_config(setting, **options)
        else:
            raise TypeError(f"setting must be a setting name or an AdministratorConfig, got {setting!r}")
        self.config = config
        self.device = torch.device(device)
        self.feature_names = FEATURE_MAPS[config.network.features]
        self.flow = self._build()
        self.mean_ = np.zeros(len(self.feature_names), dtype=np.float32)
        self.std_ = np.ones(len(self.feature_names), dtype=np.float32)
        self.node_stats_: dict[str, NodeStats] = {m: (0.0, 1.0) for m in SCORE_MODES}
        # per-graph score sums and node counts of the training and held-out states (for thresholds)
        self.calibration_: dict[str, dict[str, np.ndarray]] = {}
        self.threshold = float("nan")
        self.exit_threshold = float("nan")
        self.fit_info_: dict[str, Any] = {}
        self._traces: ShapeTraces | None = None  # see _graph_terms
        self._traced_flow: GraphFlow | None = None  # the flow of the traces
        self._setup_tensors()

    @classmethod
    def paper(cls, **options: Any) -> FlowAdministrator:
        """The paper's setting: eq. 10 summed over pedestrians, mean training threshold, memoryless switch."""
        return cls("paper", **options)

    def get_hparams(self) -> dict[str, Any]:
        """Flat options that rebuild this administrator (``FlowAdministrator(**hparams)``; saved with it)."""
        return self.config.to_hparams()

    @property
    def fitted(self) -> bool:
        return bool(self.calibration_)

    def configure(self, **values: Any) -> FlowAdministrator:
        """A copy with other decision options (fields of :class:`~sb3_crowdswitch.flows.config.DecisionConfig`),
        its thresholds recomputed from the fit's stored scores. The copy shares the fitted flow."""
        unknown = sorted(set(values) - set(DECISION_FIELDS))
        if unknown:
            raise ValueError(f"configure() takes decision settings {DECISION_FIELDS}, got {unknown}")
        new = copy.copy(self)
        new.config = self.config.replace(**values)
        if new.fitted:
            new._set_thresholds()
        return new

    # ------------------------------------------------------------------------------------------ set-up
    def _build(self) -> GraphFlow:
        network = self.network
        # the initialisation is seeded without touching the global RNG of the caller
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.training.seed)
            coupling = {name: getattr(network, name) for name in _COUPLING_SETTINGS}
            flow = GraphFlow(len(self.feature_names), depth=network.depth, **coupling)
        return flow.to(self.device).eval()

    def _setup_tensors(self) -> None:
        self._mean_t = torch.as_tensor(self.mean_, device=self.device)
        self._std_t = torch.as_tensor(self.std_, device=self.device)
        # log-determinant of the standardisation per node: makes "nll" the density in observation units
        self._log_std = float(np.log(self.std_).sum())

    # -------------------------------------------------------------------------------------- features
    def _node_features(
        self, humans: np.ndarray, mask: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """Standardised (B, n, d) features, (B, n) validity and (B,) finiteness of each state."""
        network = self.network
        valid = graph_nodes(humans, mask, network.sensing_radius)
        return self._standardised(node_features(humans, network.features), valid)

    def _standardised(
        self, feats: np.ndarray, valid: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        kept, ok = network_input(feats, valid)
        return *self._network_tensors(kept, valid), ok

    def _network_tensors(self, kept: np.ndarray, valid: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardised features and validity on the device, from :func:`network_input`'s float32 features."""
        x, nodes = torch.from_numpy(kept), torch.from_numpy(valid)
        if self.device.type != "cpu":
            x, nodes = x.to(self.device), nodes.to(self.device)
        return (x - self._mean_t) / self._std_t, nodes

    def _node_terms(self, x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n) ``-log p_Z`` and flow log-determinant per node (0 on padding), on the chosen backend (a fit's
        batches of full crowds skip the masking, as :meth:`_graph_terms` does)."""
        if self.network.backend == "dense":
            return self.flow.latent_terms(x, _padding(valid))
        nodes, edge_index, _ = crowd_graph(x, valid)  # nodes are x[valid], in row-major order
        latent, log_det = self.flow.latent_terms(nodes, edge_index)
        dense = torch.zeros((2, *valid.shape), device=x.device, dtype=latent.dtype)
        dense[0][valid], dense[1][valid] = latent, log_det
        return dense[0], dense[1]

    def _graph_terms(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(2M, B): :func:`~sb3_crowdswitch.flows.scores.sums_and_peaks` of the node terms.

        Dense crowds without padding skip the masking (``valid`` None: masking nothing changes no value). One
        crowd scored with the dense flow (a shield's step) goes through a trace per pedestrian count and
        padding: bit-identical to the eager flow at a fraction of its cost (see :mod:`sb3_crowdswitch.tracing`),
        rebuilt when the flow is.
        """
        if self.network.backend != "dense":
            return sums_and_peaks(*self._node_terms(x, valid), valid)
        nodes = _padding(valid)
        if x.shape[0] == 1 and torch.is_inference_mode_enabled():
            if self._traces is None or self._traced_flow is not self.flow:
                self._traces, self._traced_flow = ShapeTraces(CrowdTerms(self.flow)), self.flow
            return self._traces(x) if nodes is None else self._traces(x, nodes)  # a trace takes tensors only
        return sums_and_peaks(*self.flow.latent_terms(x, nodes), nodes)

    def _crowd_terms(self, x: torch.Tensor, valid: torch.Tensor, chunk: int = 4096) -> np.ndarray:
        """(2M, B) float64 :meth:`_graph_terms` of every crowd, in chunks of ``chunk`` crowds.

        No pedestrian rows at all (an empty crowd, ``human_num=0``) or no state (an empty batch) needs no
        flow: every sum is 0 and every maximum -inf, which the normalisation turns into ``empty_score``.
        """
        if x.shape[0] == 0 or x.shape[1] == 0:
            return empty_terms(len(x))
        with inference_mode():
            if x.shape[0] <= chunk:  # one call (always, when scoring online)
                terms = self._graph_terms(x, valid)
            else:
                terms = torch.cat(
                    [
                        self._graph_terms(x[k : k + chunk], valid[k : k + chunk])
                        for k in range(0, len(x), chunk)
                    ],
                    dim=1,
                )
        return terms.cpu().numpy().astype(np.float64)

    def _graph_sums(self, x: torch.Tensor, valid: torch.Tensor) -> dict[str, np.ndarray]:
        """Per-graph sums and maxima of every score mode's node terms, and the node counts."""
        counts = valid.cpu().numpy().sum(axis=1).astype(np.float64)  # numpy's sum costs less per call
        return crowd_sums(self._crowd_terms(x, valid), counts, self._log_std)

    def state_sums(self, data) -> dict[str, np.ndarray]:
        """Per-crowd sums and maxima of every score mode's node terms, and the node counts, of the finite
        states of ``data`` (what calibration scores are made of; turned into scores by :meth:`scores_of`).

        :param data: a Minari dataset, stacked observations or a list of observations.
        """
        humans, mask, _ = dataset_states(data)
        x, valid, ok = self._node_features(humans, mask)
        return self._graph_sums(x[ok], valid[ok])

    def scores_of(self, sums: dict[str, np.ndarray]) -> np.ndarray:
        """The decision's scores of crowds from their :meth:`state_sums` (``empty_score`` without nodes)."""
        decision = self.decision
        mode = decision.score_mode
        return normalised(sums, mode, decision.normalize, self.node_stats_[mode], decision.empty_score)

    # --------------------------------------------------------------------------------------- scoring
    def score(self, observation):
        """Unfamiliarity of crowd states (higher = less familiar), by the decision's score mode and
        normalisation (another choice: :meth:`configure`).

        :param observation: one crowd observation (``humans`` (n, 7), ``mask`` (n,)), a batch of them with a
            leading axis, or a list of observations; only ``humans``, ``mask`` and the obstacle entries are
            read.
        :return: a ``numpy.float64`` scalar (a ``float`` subclass) for one observation, a (B,) float64 array
            for a batch; ``empty_score`` for a state without pedestrians, NaN for a non-finite one and
            ``+inf`` for a finite one so extreme that the flow overflows.
        """
        return self.score_input(self.read(observation))

    def read(self, observation) -> CrowdInput:
        """What :meth:`score_input` needs of ``observation`` (as :meth:`score`'s): the same for every
        administrator with these network and decision options, so an ensemble reads it once for all members."""
        humans, mask, single = crowd_arrays(observation)
        network = self.network
        nodes = graph_nodes(humans, mask, network.sensing_radius)
        features, finite = network_input(node_features(humans, network.features), nodes)
        # an observation without obstacle entries has no obstacle to score (obstacle_distances: inf)
        obstacles = not (isinstance(observation, dict) and "obstacles" not in observation)
        gap = None
        if obstacles and self.decision.obstacle_score > -math.inf:
            gap = obstacle_distances(observation, len(humans))
        return CrowdInput(features, nodes, finite, single, gap)

    def score_input(self, crowd: CrowdInput):
        """:meth:`score` of observations already :meth:`read` (by this or an identically configured
        administrator)."""
        x, valid = self._network_tensors(crowd.features, crowd.nodes)
        counts = crowd.nodes.sum(axis=1).astype(np.float64)
        decision = self.decision
        mode = decision.score_mode
        total, peak = mode_sums(self._crowd_terms(x, valid), counts, self._log_std, mode)
        scores = combined(
            total, peak, counts, decision.normalize, self.node_stats_[mode], decision.empty_score
        )
        # a finite state so far out that the flow overflows (positions of 1e30 m) is as unfamiliar as it gets
        scores = np.where(crowd.finite, np.where(np.isnan(scores), np.inf, scores), np.nan)
        gap = crowd.obstacle_gap
        if gap is not None:
            radius = self.network.sensing_radius
            reach = math.inf if radius is None else radius
            near = np.isfinite(gap) & (gap <= reach)  # inf: no obstacle at all
            scores = np.where(near, np.maximum(scores, self.decision.obstacle_score), scores)
            scores = np.where(np.isnan(gap), np.nan, scores)
        return np.float64(scores[0]) if crowd.single else scores

    # --------------------------------------------------------------------------------------- fitting
    def fit(self, data, progress_bar: bool = False, groups: np.ndarray | None = None) -> FlowAdministrator:
        """Fit the flow by maximum likelihood, then set the normalisation statistics and the thresholds.

        :param data: a Minari dataset of crowd observations, a stacked observation dict (leading batch axis)
            or a list of observations. States without pedestrians (within ``sensing_radius``) carry no
            density and are skipped.
        :param progress_bar: show a tqdm bar over epochs with the training and held-out losses.
        :param groups: (B,) episode of each state of stacked observations, so that whole episodes are held
            out (Minari data carries its own).
        :return: self
        """
        started = time.perf_counter()
        network = self.network
        humans, mask, feats, valid, groups, skipped = fit_states(
            data, groups, network.features, network.sensing_radius
        )
        training = self.training
        if training.val_fraction == 0:
            train, val = np.arange(len(humans)), np.zeros(0, dtype=np.int64)
        else:
            train, val = held_out_split(len(humans), groups, training.val_fraction, training.seed)

        # standardisation from the training split's pedestrians (the graph's nodes)
        self.mean_, self.std_ = standardisation(feats[train][valid[train]], self.feature_names)
        self._setup_tensors()
        x, valid, _ = self._node_features(humans, mask)

        self.flow = self._build()
        epochs, best_val = train_flow(
            self.flow, self._loss, (x[train], valid[train]), (x[val], valid[val]), training, progress_bar
        )

        train_sums = self._graph_sums(x[train], valid[train])
        val_sums = self._graph_sums(x[val], valid[val]) if len(val) else train_sums
        self.node_stats_ = node_stats(train_sums)
        self.calibration_ = {"train": train_sums, "val": val_sums}
        self._set_thresholds()
        self.fit_info_ = {
            "states": int(len(humans)),
            "train_states": int(len(train)),
            "val_states": int(len(val)),
            "skipped_states": skipped,
            "epochs": epochs,
            "best_val_loss_per_node": best_val,
            "seconds": time.perf_counter() - started,
        }
        return self

    def _loss(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Full negative log-likelihood per node (the flow's own training objective)."""
        latent, log_det = self._node_terms(x, valid)
        return (latent - log_det).sum() / valid.sum()

    # ------------------------------------------------------------------------------------ thresholds
    def _set_thresholds(self) -> None:
        if not self.calibration_:
            raise RuntimeError("the administrator is not fitted")
        scores = self.scores_of(self.calibration_[calibration_split(self.decision)])
        self.threshold, self.exit_threshold = decision_thresholds(self.decision, scores)

    def calibrate(self, data) -> FlowAdministrator:
        """Recompute the quantile thresholds on another held-out set of familiar states (split conformal).

        :param data: a Minari dataset, stacked observations or a list of observations of familiar states.
        :return: self
        """
        sums = self.state_sums(data)
        self.calibration_ = {"train": self.calibration_.get("train", sums), "val": sums}
        self._set_thresholds()
        return self

    # ------------------------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write weights, options, normalisation statistics, calibration scores and thresholds to one file
        (``torch.save`` with a content checksum; reload with :meth:`load` or
        :func:`~sb3_crowdswitch.flows.loading.load_administrator`, which read it with ``weights_only=True``,
        so loading runs no code, and refuse a damaged file)."""
        write_blob(self.to_blob(), path)

    def to_blob(self) -> dict[str, Any]:
        """Everything :meth:`save` writes, as a dict of tensors, lists and numbers (``weights_only`` safe)."""
        if not self.fitted:
            raise RuntimeError("fit the administrator before saving it")
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "hparams": self.get_hparams(),
            "state_dict": {k: v.cpu() for k, v in self.flow.state_dict().items()},
            **fitted_state_blob(self),
        }

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> FlowAdministrator:
        """Load an administrator written by :meth:`save`.

        :raises FileNotFoundError: no file at ``path``.
        :raises ValueError: naming the file and what is wrong: not a FlowAdministrator file, another file
            version, content that does not match its checksum, or a schema error (shapes, non-finite values,
            a non-positive ``std``, a malformed calibration entry, ...).
        """
        return cls.from_blob(read_blob(path, {FILE_FORMAT: FILE_VERSION}, device), str(path), device)

    @classmethod
    def from_blob(cls, blob: dict[str, Any], source: str = "blob", device: str = "cpu") -> FlowAdministrator:
        """Rebuild an administrator from :meth:`to_blob`'s dict after checking its schema; ``source`` names it
        in errors.

        :raises ValueError: ``"'<source>' is a damaged FlowAdministrator file: <what is wrong>"``.
        """
        try:
            require(isinstance(blob, dict), "not a dict")
            hparams = blob["hparams"]
            require(
                isinstance(hparams, dict) and all(isinstance(k, str) for k in hparams),
                "hparams must be a dict",
            )
            config = administrator_config(**hparams)
            # checked before anything is built, so a file's options cannot make loading allocate more than
            # the file holds
            check_architecture(config.network, blob["state_dict"])
            adm = cls(config, device=device)
            check_state_dict(blob["state_dict"], adm.flow.state_dict(), "state_dict")
            adm.flow.load_state_dict(blob["state_dict"])
            restore_fitted_state(adm, blob)
        except (KeyError, TypeError, RuntimeError, ValueError) as err:
            raise damaged(source, "FlowAdministrator", err) from err
        adm._setup_tensors()
        adm.flow.eval()
        return adm

    def __repr__(self) -> str:
        state = f"threshold={self.threshold:.4g}" if self.fitted else "unfitted"
        decision = self.decision
        return (
            f"FlowAdministrator(setting={self.setting!r}, score_mode={decision.score_mode!r}, "
            f"normalize={decision.normalize!r}, threshold_mode={decision.threshold_mode!r}, {state})"
        )
