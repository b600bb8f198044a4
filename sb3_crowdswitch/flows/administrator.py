"""FlowAdministrator: the paper's switching administrator, a graph normalizing flow scoring crowd familiarity."""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_crowdswitch.flows.data import (
    FEATURE_MAPS,
    crowd_arrays,
    dataset_states,
    node_features,
    obstacle_distances,
)
from sb3_crowdswitch.flows.files import (
    calibration_sums,
    check_state_dict,
    finite_number,
    float_vector,
    read_blob,
    require,
    write_blob,
)
from sb3_crowdswitch.flows.flow import GraphFlow
from sb3_crowdswitch.flows.graph import crowd_graph
from sb3_crowdswitch.tracing import ShapeTraces

FILE_FORMAT = "sb3_crowdswitch.FlowAdministrator"
FILE_VERSION = 3  # 3: a content checksum; 2: per-graph maxima of the node terms with the calibration scores
SCORE_MODES = ("latent", "nll")
NORMALIZATIONS = ("sum", "node", "zstat", "max")
THRESHOLD_MODES = ("mean", "quantile")

#: the decision settings of each named setting (the network and training options are shared)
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
DECISION_KEYS = tuple(SETTINGS["paper"]) + ("empty_score", "obstacle_score")
_PRESET: Any = object()  # "take the setting's value" (None is a meaningful exit_false_alarm: no hysteresis)


class FlowAdministrator:
    """
    Switching administrator of Matsumoto et al. (Sec. IV.B-C): a graph normalizing flow over the pedestrians
    of a crowd state; the higher :meth:`score`, the less familiar the state, and a shield hands control to the
    rule-based fallback when it exceeds :attr:`threshold`.

    Nodes are the valid pedestrian rows of the observation (``mask`` 1) of a fully connected graph. Their
    features are a fixed bijection of each pedestrian's robot-frame position and velocity (``features``),
    standardised by the training data's statistics -- no learned encoder, because an encoder trained jointly
    with the flow can shrink its features for free and collapse the likelihood (flows_shields.md, section 2).
    The default ``"logpolar"`` features (log distance, bearing, radial and tangential velocity) make the
    density resolve near pedestrians finely: on Cartesian features a crowd gathered around the robot sits at
    the mode of a wide crowd's density and looks *more* familiar than the training states themselves.

    The flow is ``depth`` blocks of RealNVP affine couplings (mask ``b`` on the features, then ``1 - b``;
    eqs. 7-8) whose scale and shift are GATv2 nets over the pedestrian graph, with bounded log-scales and a
    standard normal prior per node.  The score is invariant to the order of pedestrians and ignores padded
    rows.

    Scores (``score_mode``): ``"latent"`` is eq. 10, ``-log p_Z(f(s))``; ``"nll"`` is the full
    ``-log p_X(s)`` (eq. 10 plus the flow's and the standardisation's log-determinants).  Both are sums over
    pedestrians, so they grow with the crowd; ``normalize`` makes them comparable across crowd sizes:
    ``"sum"`` (the paper), ``"node"`` (mean per pedestrian), ``"zstat"`` (``(tau - N m) / (sqrt(N) s)``
    with the per-pedestrian mean ``m`` and spread ``s`` of the training scores, which equalises the mean and
    the spread across N -- for the latent score under the model it is the chi-square z-statistic) or
    ``"max"`` (the largest per-pedestrian term: the state is as unfamiliar as its least familiar pedestrian,
    judged in the context of the others through the GATv2 couplings; one odd pedestrian is not averaged away
    by a familiar rest of the crowd).  ``sensing_radius`` limits the graph to pedestrians within that distance
    of the robot, for fitting and scoring alike -- the range of a real robot's pedestrian detector, and the
    part of the crowd that can reach the robot before the fallback reacts.
    An empty crowd has no density to speak of; it scores ``empty_score`` (default ``-inf``: always
    familiar, so the learned policy keeps control when nobody is around; pass ``+inf`` to hand empty scenes
    to the fallback instead).  A state with a non-finite pedestrian feature scores NaN (shields fail safe); a
    finite one so extreme that the flow overflows (e.g. positions of 1e30 m) scores ``+inf``.
    The flow models pedestrians only, and the training crowds had no static obstacles: a state with a real
    obstacle edge within ``sensing_radius`` (anywhere, without one) scores at least ``obstacle_score``
    (default ``+inf``: the fallback drives near walls and pillars the learned policy never saw; ``-inf``
    ignores obstacles); a non-finite obstacle edge scores NaN.

    Thresholds (``threshold_mode``), set by :meth:`fit`: ``"mean"`` of the training scores (the paper; it
    flags about half of familiar states) or ``"quantile"``: the split-conformal ``1 - false_alarm`` quantile
    of the held-out scores, so about ``false_alarm`` of familiar states are flagged.  ``exit_threshold`` (the
    ``1 - exit_false_alarm`` quantile; equal to ``threshold`` when ``exit_false_alarm`` is None) and
    ``min_dwell`` are the hysteresis defaults shields take from the administrator.

    ``setting`` picks the decision options: ``"paper"`` (latent score summed over pedestrians, mean
    threshold, memoryless switch), ``"calibrated"`` (NLL z-statistic, 5 % held-out quantile, exit at the
    80th percentile, 4-step dwell) or ``"local"`` (pedestrians within 4 m, the largest per-pedestrian NLL,
    10 % held-out quantile, exit at the 70th percentile, 4-step dwell); explicit arguments override it.

    :param setting: ``"calibrated"`` (default), ``"paper"`` or ``"local"``.
    :param score_mode: ``"latent"`` (eq. 10) or ``"nll"``.
    :param normalize: ``"sum"``, ``"node"``, ``"zstat"`` or ``"max"``.
    :param threshold_mode: ``"mean"`` or ``"quantile"``.
    :param false_alarm: target share of familiar states above ``threshold`` (quantile mode).
    :param exit_false_alarm: share of familiar states above ``exit_threshold`` (>= ``false_alarm``); None
        for no hysteresis.
    :param min_dwell: steps a shield stays on the fallback once it takes over (1 = memoryless).
    :param empty_score: score of a crowd without pedestrians (within ``sensing_radius``).
    :param obstacle_score: score floor of a state with a static obstacle edge in range (obstacle scenarios).
    :param sensing_radius: only pedestrians whose centre is within this distance (m) of the robot's are
        nodes; None (the ``paper`` and ``calibrated`` settings) takes the whole crowd. Part of the fit: the
        flow learns the density of the crowd within the radius.
    :param features: node features, ``"logpolar"`` (default) or ``"cartesian"`` (px, py, vx, vy). Both are
        bijections of position and velocity: constant columns (radius) or functions of others (dist) would
        make the density degenerate. The ``nll`` score is the density of these features.
    :param depth: number of coupling blocks (2 couplings each).
    :param hidden: width of the GATv2 conditioners.
    :param heads: attention heads per GATv2 layer.
    :param conv_layers: GATv2 layers per conditioner.
    :param scale_clamp: bound on each coupling's log-scale (``c * tanh(s / c)``).
    :param share_conditioner: one GATv2 net for scale and shift per coupling; False = the paper's two nets.
    :param noise_std: Gaussian noise added to the standardised features while training (a dequantisation:
        most pedestrians walk at exactly v_pref, a circle the density could otherwise spike on).
    :param learning_rate: Adam learning rate.
    :param weight_decay: Adam weight decay.
    :param batch_size: crowd states per gradient step.
    :param max_epochs: upper bound on training epochs.
    :param patience: epochs without a better held-out loss before training stops (best weights are kept).
    :param val_fraction: share of the data held out (whole episodes for Minari data) for early stopping and
        the quantile threshold.
    :param max_grad_norm: gradient-norm clip.
    :param seed: seed of the initialisation, the split, the shuffling and the noise (the fit is deterministic
        for a given seed and thread count).
    :param backend: ``"dense"`` (default) evaluates each GATv2Conv on the padded (B, n, n) attention with its
        own parameters -- the same function as PyG's message passing without its per-call overhead (about
        1.5x faster here, for one crowd and for training batches); ``"pyg"`` runs ``GATv2Conv.forward`` on a
        batched ``edge_index``. Both give the same scores (tested).
    :param device: torch device.
    """

    def __init__(
        self,
        setting: str = "calibrated",
        *,
        score_mode: str | None = None,
        normalize: str | None = None,
        threshold_mode: str | None = None,
        false_alarm: float | None = None,
        exit_false_alarm: float | None = _PRESET,
        min_dwell: int | None = None,
        empty_score: float = float("-inf"),
        obstacle_score: float = float("inf"),
        sensing_radius: float | None = _PRESET,
        features: str = "logpolar",
        depth: int = 2,
        hidden: int = 64,
        heads: int = 4,
        conv_layers: int = 1,
        scale_clamp: float = 2.0,
        share_conditioner: bool = True,
        noise_std: float = 0.02,
        learning_rate: float = 3e-3,
        weight_decay: float = 0.0,
        batch_size: int = 256,
        max_epochs: int = 100,
        patience: int = 12,
        val_fraction: float = 0.25,
        max_grad_norm: float = 10.0,
        seed: int = 0,
        backend: str = "dense",
        device: str = "cpu",
    ) -> None:
        if setting not in SETTINGS:
            raise ValueError(f"unknown setting {setting!r}; known: {sorted(SETTINGS)}")
        preset = SETTINGS[setting]
        self.setting = setting
        self.score_mode = preset["score_mode"] if score_mode is None else score_mode
        self.normalize = preset["normalize"] if normalize is None else normalize
        self.threshold_mode = preset["threshold_mode"] if threshold_mode is None else threshold_mode
        self.false_alarm = preset["false_alarm"] if false_alarm is None else float(false_alarm)
        self.exit_false_alarm = (
            preset["exit_false_alarm"] if exit_false_alarm is _PRESET else exit_false_alarm
        )
        self.min_dwell = preset["min_dwell"] if min_dwell is None else int(min_dwell)
        self.empty_score = float(empty_score)
        self.obstacle_score = float(obstacle_score)
        if sensing_radius is _PRESET:
            sensing_radius = preset.get("sensing_radius")
        if sensing_radius is not None and not (math.isfinite(sensing_radius) and sensing_radius > 0):
            raise ValueError(f"sensing_radius must be a positive distance or None, got {sensing_radius!r}")
        self.sensing_radius = None if sensing_radius is None else float(sensing_radius)
        if features not in FEATURE_MAPS:
            raise ValueError(f"features must be one of {sorted(FEATURE_MAPS)}, got {features!r}")
        self.features = features
        self.feature_names = FEATURE_MAPS[features]
        self.depth, self.hidden, self.heads, self.conv_layers = (
            int(depth),
            int(hidden),
            int(heads),
            int(conv_layers),
        )
        self.scale_clamp, self.share_conditioner = float(scale_clamp), bool(share_conditioner)
        self.noise_std, self.learning_rate, self.weight_decay = (
            float(noise_std),
            float(learning_rate),
            float(weight_decay),
        )
        self.batch_size, self.max_epochs, self.patience = int(batch_size), int(max_epochs), int(patience)
        self.val_fraction, self.max_grad_norm, self.seed = (
            float(val_fraction),
            float(max_grad_norm),
            int(seed),
        )
        if backend not in ("dense", "pyg"):
            raise ValueError(f"backend must be 'dense' or 'pyg', got {backend!r}")
        self.backend = backend
        self.device = torch.device(device)
        self._check_decision()
        if self.noise_std < 0 or self.batch_size < 1 or self.max_epochs < 1 or self.patience < 1:
            raise ValueError("noise_std must be >= 0 and batch_size, max_epochs, patience >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        self.flow = self._build()
        self.mean_ = np.zeros(len(self.feature_names), dtype=np.float32)
        self.std_ = np.ones(len(self.feature_names), dtype=np.float32)
        self.node_stats_: dict[str, tuple[float, float]] = {m: (0.0, 1.0) for m in SCORE_MODES}
        # per-graph score sums and node counts of the training and held-out states (for thresholds)
        self.calibration_: dict[str, dict[str, np.ndarray]] = {}
        self.threshold = float("nan")
        self.exit_threshold = float("nan")
        self.fit_info_: dict[str, Any] = {}
        self._traces: ShapeTraces | None = None  # see _graph_terms
        self._setup_tensors()

    @classmethod
    def paper(cls, **kwargs: Any) -> FlowAdministrator:
        """The paper's setting: eq. 10 summed over pedestrians, mean training threshold, memoryless switch."""
        return cls(setting="paper", **kwargs)

    # ------------------------------------------------------------------------------------------ set-up
    def _check_decision(self) -> None:
        if self.score_mode not in SCORE_MODES:
            raise ValueError(f"score_mode must be one of {SCORE_MODES}, got {self.score_mode!r}")
        if self.normalize not in NORMALIZATIONS:
            raise ValueError(f"normalize must be one of {NORMALIZATIONS}, got {self.normalize!r}")
        if self.threshold_mode not in THRESHOLD_MODES:
            raise ValueError(f"threshold_mode must be one of {THRESHOLD_MODES}, got {self.threshold_mode!r}")
        if not 0.0 < self.false_alarm < 1.0:
            raise ValueError(f"false_alarm must be in (0, 1), got {self.false_alarm}")
        if self.exit_false_alarm is not None and not self.false_alarm <= self.exit_false_alarm < 1.0:
            raise ValueError(
                f"exit_false_alarm must be in [false_alarm, 1) or None, got {self.exit_false_alarm}"
            )
        if self.min_dwell < 1:
            raise ValueError(f"min_dwell must be >= 1, got {self.min_dwell}")
        if math.isnan(self.empty_score) or math.isnan(self.obstacle_score):
            raise ValueError("empty_score and obstacle_score must not be NaN")

    def _build(self) -> GraphFlow:
        # the initialisation is seeded without touching the global RNG of the caller
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            flow = GraphFlow(
                len(self.feature_names),
                depth=self.depth,
                hidden=self.hidden,
                heads=self.heads,
                conv_layers=self.conv_layers,
                scale_clamp=self.scale_clamp,
                share_conditioner=self.share_conditioner,
            )
        return flow.to(self.device).eval()

    def _setup_tensors(self) -> None:
        self._mean_t = torch.as_tensor(self.mean_, device=self.device)
        self._std_t = torch.as_tensor(self.std_, device=self.device)
        # log-determinant of the standardisation per node: makes "nll" the density in observation units
        self._log_std = float(np.log(self.std_).sum())

    def get_hparams(self) -> dict[str, Any]:
        """Constructor arguments that rebuild this administrator (saved with it)."""
        keys = (
            "setting score_mode normalize threshold_mode false_alarm exit_false_alarm min_dwell empty_score "
            "obstacle_score sensing_radius features depth hidden heads conv_layers scale_clamp share_conditioner noise_std learning_rate weight_decay "
            "batch_size max_epochs patience val_fraction max_grad_norm seed backend"
        ).split()
        hparams = {k: getattr(self, k) for k in keys}
        return hparams

    @property
    def fitted(self) -> bool:
        return bool(self.calibration_)

    # -------------------------------------------------------------------------------------- features
    def _valid(self, humans: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(B, n) nodes of the graph: real pedestrians, within ``sensing_radius`` when one is set."""
        valid = mask > 0.5
        if self.sensing_radius is not None:
            with np.errstate(invalid="ignore"):  # a NaN position stays a node, so its state scores NaN
                far = np.hypot(humans[..., 0], humans[..., 1]) > self.sensing_radius
            valid &= ~far
        return valid

    def _node_features(
        self, humans: np.ndarray, mask: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """Standardised (B, n, d) features, (B, n) validity and (B,) finiteness of each state."""
        feats = node_features(humans, self.features)
        valid = self._valid(humans, mask)
        finite = np.isfinite(feats).all(axis=2) | ~valid
        ok = finite.all(axis=1)
        # padded and broken rows are zeroed so nothing non-finite reaches the network (broken states score NaN)
        feats = np.where((valid & ok[:, None])[..., None], feats, 0.0).astype(np.float32)
        x = (torch.from_numpy(feats).to(self.device) - self._mean_t) / self._std_t
        return x, torch.from_numpy(valid).to(self.device), ok

    def _node_terms(self, x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n) latent and nll terms per node (0 on padding), on the chosen backend."""
        if self.backend == "dense":
            return self.flow.node_terms(x, valid)
        nodes, edge_index, _ = crowd_graph(x, valid)  # nodes are x[valid], in row-major order
        latent, nll = self.flow.node_terms(nodes, edge_index)
        dense = torch.zeros((2, *valid.shape), device=x.device, dtype=latent.dtype)
        dense[0][valid], dense[1][valid] = latent, nll
        return dense[0], dense[1]

    def _graph_terms(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(4, B): per-graph sums and maxima of the latent and nll node terms (maxima -inf without nodes).

        One crowd scored with the dense flow (a shield's step) goes through a trace per pedestrian count:
        bit-identical to the eager flow at a fraction of its cost (see :mod:`sb3_crowdswitch.tracing`),
        rebuilt when the flow is.
        """
        if self.backend == "dense" and len(x) == 1 and torch.is_inference_mode_enabled():
            if self._traces is None or self._traces.module.flow is not self.flow:
                self._traces = ShapeTraces(_GraphTerms(self.flow))
            return self._traces(x, valid)
        return sums_and_peaks(*self._node_terms(x, valid), valid)

    @torch.inference_mode()
    def _graph_sums(self, x: torch.Tensor, valid: torch.Tensor, chunk: int = 4096) -> dict[str, np.ndarray]:
        """Per-graph sums and maxima of the latent and nll node terms, and the node counts.

        No pedestrian rows at all (an empty crowd, ``human_num=0``) or no state (an empty batch) needs no
        flow: every sum is 0 and every maximum -inf, which :meth:`_normalised` turns into ``empty_score``.
        """
        if x.shape[0] == 0 or x.shape[1] == 0:
            zeros = np.zeros(len(x))
            return {
                "latent": zeros,
                "nll": zeros,
                "latent_max": zeros - np.inf,
                "nll_max": zeros - np.inf,
                "count": zeros,
            }
        if len(x) <= chunk:  # one call (always, when scoring online)
            terms = self._graph_terms(x, valid)
        else:
            terms = torch.cat(
                [self._graph_terms(x[k : k + chunk], valid[k : k + chunk]) for k in range(0, len(x), chunk)],
                dim=1,
            )
        terms = terms.cpu().numpy().astype(np.float64)
        counts = valid.sum(dim=1).cpu().numpy().astype(np.float64)
        return {
            "latent": terms[0],
            "nll": terms[1] + counts * self._log_std,
            "latent_max": terms[2],
            "nll_max": terms[3] + self._log_std,
            "count": counts,
        }

    def _normalised(self, sums: dict[str, np.ndarray], score_mode: str, normalize: str) -> np.ndarray:
        total, count = sums[score_mode], sums["count"]
        with np.errstate(divide="ignore", invalid="ignore"):
            if normalize == "sum":
                out = total.copy()
            elif normalize == "max":
                out = sums[f"{score_mode}_max"].copy()
            elif normalize == "node":
                out = total / count
            else:
                m, s = self.node_stats_[score_mode]
                out = (total - count * m) / (np.sqrt(count) * s)
        return np.where(count > 0, out, self.empty_score)

    # --------------------------------------------------------------------------------------- scoring
    def score(self, observation, score_mode: str | None = None, normalize: str | None = None):
        """Unfamiliarity of crowd states (higher = less familiar).

        :param observation: one crowd observation (``humans`` (n, 7), ``mask`` (n,)), a batch of them with a
            leading axis, or a list of observations; only ``humans`` and ``mask`` are read.
        :param score_mode: override of :attr:`score_mode` for this call.
        :param normalize: override of :attr:`normalize` for this call.
        :return: a ``numpy.float64`` scalar (a ``float`` subclass) for one observation, a (B,) float64 array
            for a batch; ``empty_score`` for a state without pedestrians, NaN for a non-finite one and
            ``+inf`` for a finite one so extreme that the flow overflows.
        """
        score_mode = score_mode or self.score_mode
        normalize = normalize or self.normalize
        if score_mode not in SCORE_MODES or normalize not in NORMALIZATIONS:
            raise ValueError(f"bad score_mode {score_mode!r} or normalize {normalize!r}")
        humans, mask, single = crowd_arrays(observation)
        x, valid, ok = self._node_features(humans, mask)
        scores = self._normalised(self._graph_sums(x, valid), score_mode, normalize)
        # a finite state so far out that the flow overflows (positions of 1e30 m) is as unfamiliar as it gets
        scores = np.where(ok, np.where(np.isnan(scores), np.inf, scores), np.nan)
        if self.obstacle_score > -math.inf:
            reach = math.inf if self.sensing_radius is None else self.sensing_radius
            gap = obstacle_distances(observation, len(scores))
            near = np.isfinite(gap) & (gap <= reach)  # inf: no obstacle at all
            scores = np.where(near, np.maximum(scores, self.obstacle_score), scores)
            scores = np.where(np.isnan(gap), np.nan, scores)
        return np.float64(scores[0]) if single else scores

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
        humans, mask, found = dataset_states(data)
        if groups is not None:
            groups = np.asarray(groups).reshape(-1)
            if len(groups) != len(humans):
                raise ValueError(f"groups has {len(groups)} entries for {len(humans)} states")
        else:
            groups = found
        valid = self._valid(humans, mask)
        feats = node_features(humans, self.features)
        finite = (np.isfinite(feats).all(axis=2) | ~valid).all(axis=1)
        keep = valid.any(axis=1) & finite
        if keep.sum() < 2:
            where = "" if self.sensing_radius is None else f" within {self.sensing_radius} m of the robot"
            raise ValueError(f"need at least 2 finite crowd states with pedestrians{where} to fit the flow")
        humans, mask, feats, valid = humans[keep], mask[keep], feats[keep], valid[keep]
        groups = groups[keep] if groups is not None else None
        train, val = self._split(len(humans), groups)

        # standardisation from the training split's pedestrians (the graph's nodes)
        rows = feats[train][valid[train]]
        std = rows.std(axis=0)
        constant = [self.feature_names[k] for k in np.flatnonzero(std < 1e-6)]
        if constant:
            raise ValueError(
                f"feature(s) {constant} are constant in the training data: the flow cannot fit them"
            )
        self.mean_, self.std_ = rows.mean(axis=0).astype(np.float32), std.astype(np.float32)
        self._setup_tensors()
        x, valid, _ = self._node_features(humans, mask)

        self.flow = self._build()
        epochs, best_val = self._train(x[train], valid[train], x[val], valid[val], progress_bar)

        train_sums = self._graph_sums(x[train], valid[train])
        val_sums = self._graph_sums(x[val], valid[val]) if len(val) else train_sums
        for mode in SCORE_MODES:
            total, count = train_sums[mode], train_sums["count"]
            m = float(total.sum() / count.sum())
            s = float(np.sqrt(np.sum((total - count * m) ** 2) / count.sum()))
            self.node_stats_[mode] = (m, max(s, 1e-12))
        self.calibration_ = {"train": train_sums, "val": val_sums}
        self._set_thresholds()
        self.fit_info_ = {
            "states": int(len(humans)),
            "train_states": int(len(train)),
            "val_states": int(len(val)),
            "skipped_states": int((~keep).sum()),
            "epochs": epochs,
            "best_val_loss_per_node": best_val,
            "seconds": time.perf_counter() - started,
        }
        return self

    def _split(self, n: int, groups: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Train / held-out indices for early stopping and the quantile thresholds."""
        if self.val_fraction == 0:
            return np.arange(n), np.zeros(0, dtype=np.int64)
        return held_out_split(n, groups, self.val_fraction, self.seed)

    def _loss(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Full negative log-likelihood per node (the flow's own training objective)."""
        _, nll = self._node_terms(x, valid)
        return nll.sum() / valid.sum()

    def _train(self, x_tr, v_tr, x_val, v_val, progress_bar: bool) -> tuple[int, float]:
        generator = torch.Generator().manual_seed(self.seed)
        optimizer = torch.optim.Adam(
            self.flow.parameters(), lr=self.learning_rate, weight_decay=self.weight_decay
        )
        best, best_state, stale = math.inf, copy.deepcopy(self.flow.state_dict()), 0
        bar = None
        if progress_bar:
            from tqdm.auto import tqdm

            bar = tqdm(total=self.max_epochs, desc="flow epochs", leave=False)
        has_val = len(x_val) > 0
        epochs = 0
        for _ in range(self.max_epochs):
            epochs += 1
            self.flow.train()
            order = torch.randperm(len(x_tr), generator=generator)
            losses = []
            for start in range(0, len(order), self.batch_size):
                idx = order[start : start + self.batch_size]
                xb = x_tr[idx]
                if self.noise_std > 0:
                    xb = xb + self.noise_std * torch.randn(xb.shape, generator=generator).to(xb.device)
                loss = self._loss(xb, v_tr[idx])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.flow.parameters(), self.max_grad_norm)
                optimizer.step()
                losses.append(loss.item())
            self.flow.eval()
            with torch.inference_mode():
                monitored = self._loss(x_val, v_val).item() if has_val else float(np.mean(losses))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(train=f"{np.mean(losses):.3f}", val=f"{monitored:.3f}")
            if monitored < best - 1e-4:
                best, best_state, stale = monitored, copy.deepcopy(self.flow.state_dict()), 0
            else:
                stale += 1
                if stale >= self.patience:
                    break
        if bar is not None:
            bar.close()
        self.flow.load_state_dict(best_state)
        self.flow.eval()
        return epochs, best

    # ------------------------------------------------------------------------------------ thresholds
    def _set_thresholds(self) -> None:
        if not self.calibration_:
            raise RuntimeError("the administrator is not fitted")
        if self.threshold_mode == "mean":
            train = self._normalised(self.calibration_["train"], self.score_mode, self.normalize)
            self.threshold = float(np.mean(train[np.isfinite(train)]))
            self.exit_threshold = self.threshold
            return
        val = self._normalised(self.calibration_["val"], self.score_mode, self.normalize)
        self.threshold, self.exit_threshold = quantile_thresholds(
            val, self.false_alarm, self.exit_false_alarm
        )

    def _state_sums(self, data) -> dict[str, np.ndarray]:
        """:meth:`_graph_sums` of the finite states of ``data`` (what calibration scores are made of)."""
        humans, mask, _ = dataset_states(data)
        x, valid, ok = self._node_features(humans, mask)
        return self._graph_sums(x[ok], valid[ok])

    def calibrate(self, data) -> FlowAdministrator:
        """Recompute the quantile thresholds on another held-out set of familiar states (split conformal).

        :param data: a Minari dataset, stacked observations or a list of observations of familiar states.
        :return: self
        """
        sums = self._state_sums(data)
        self.calibration_ = {"train": self.calibration_.get("train", sums), "val": sums}
        self._set_thresholds()
        return self

    def configure(self, **settings: Any) -> FlowAdministrator:
        """A copy with other decision settings (``score_mode``, ``normalize``, ``threshold_mode``,
        ``false_alarm``, ``exit_false_alarm``, ``min_dwell``, ``empty_score``), its thresholds recomputed from
        the fit's stored scores. The copy shares the fitted flow (no refit, no extra memory)."""
        unknown = set(settings) - set(DECISION_KEYS)
        if unknown:
            raise ValueError(f"configure() takes decision settings {DECISION_KEYS}, got {sorted(unknown)}")
        new = copy.copy(self)
        for key, value in settings.items():
            setattr(new, key, value)
        new._check_decision()
        if new.fitted:
            new._set_thresholds()
        return new

    # ------------------------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write weights, hyperparameters, normalisation statistics, calibration scores and thresholds to one
        file (``torch.save`` with a content checksum; reload with :meth:`load`, which reads it with
        ``weights_only=True``, so loading runs no code, and refuses a damaged file)."""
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
            "mean": self.mean_.tolist(),
            "std": self.std_.tolist(),
            "node_stats": {k: list(v) for k, v in self.node_stats_.items()},
            "calibration": {
                split: {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in sums.items()}
                for split, sums in self.calibration_.items()
            },
            "threshold": self.threshold,
            "exit_threshold": self.exit_threshold,
            "fit_info": {k: v for k, v in self.fit_info_.items() if isinstance(v, (int, float, str))},
        }

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> FlowAdministrator:
        """Load an administrator written by :meth:`save`.

        :raises FileNotFoundError: no file at ``path``.
        :raises ValueError: naming the file and what is wrong: not a FlowAdministrator file, another file
            version, content that does not match its checksum, or a schema error (shapes, non-finite values,
            a non-positive ``std``, a malformed calibration entry, ...).
        """
        return cls.from_blob(read_blob(path, FILE_FORMAT, FILE_VERSION, device), str(path), device)

    @classmethod
    def from_blob(cls, blob: dict[str, Any], source: str = "blob", device: str = "cpu") -> FlowAdministrator:
        """Rebuild an administrator from :meth:`to_blob`'s dict after checking its schema; ``source`` names it
        in errors.

        :raises ValueError: ``"'<source>' is a damaged FlowAdministrator file: <what is wrong>"``.
        """
        try:
            require(isinstance(blob, dict), "not a dict")
            hparams = blob["hparams"]
            require(isinstance(hparams, dict), "hparams must be a dict")
            _check_architecture(hparams, blob["state_dict"])
            adm = cls(**hparams, device=device)
            check_state_dict(blob["state_dict"], adm.flow.state_dict(), "state_dict")
            adm.flow.load_state_dict(blob["state_dict"])
            width = len(adm.feature_names)
            adm.mean_ = float_vector(blob["mean"], "mean", width)
            adm.std_ = float_vector(blob["std"], "std", width)
            require(bool((adm.std_ > 0).all()), f"std must be positive, got {adm.std_.tolist()}")
            stats = blob["node_stats"]
            require(
                isinstance(stats, dict) and set(stats) == set(SCORE_MODES),
                f"node_stats must hold {SCORE_MODES}",
            )
            adm.node_stats_ = {}
            for mode in SCORE_MODES:
                float_vector(stats[mode], f"node_stats[{mode!r}]", 2)
                mean, spread = float(stats[mode][0]), float(stats[mode][1])
                require(spread > 0, f"node_stats[{mode!r}] spread must be positive, got {spread}")
                adm.node_stats_[mode] = (mean, spread)
            calibration = blob["calibration"]
            require(
                isinstance(calibration, dict) and set(calibration) == {"train", "val"},
                "calibration must hold the 'train' and 'val' splits",
            )
            adm.calibration_ = {
                split: calibration_sums(sums, f"calibration[{split!r}]")
                for split, sums in calibration.items()
            }
            adm.threshold = finite_number(blob["threshold"], "threshold")
            adm.exit_threshold = finite_number(blob["exit_threshold"], "exit_threshold")
            require(adm.exit_threshold <= adm.threshold, "exit_threshold must be <= threshold")
            fit_info = blob.get("fit_info", {})
            require(isinstance(fit_info, dict), "fit_info must be a dict")
            adm.fit_info_ = dict(fit_info)
        except (KeyError, TypeError, RuntimeError, ValueError) as err:
            what = f"missing entry {err}" if isinstance(err, KeyError) else str(err)
            raise ValueError(f"{source!r} is a damaged FlowAdministrator file: {what}") from err
        adm._setup_tensors()
        adm.flow.eval()
        return adm

    def __repr__(self) -> str:
        state = f"threshold={self.threshold:.4g}" if self.fitted else "unfitted"
        return (
            f"FlowAdministrator(setting={self.setting!r}, score_mode={self.score_mode!r}, "
            f"normalize={self.normalize!r}, threshold_mode={self.threshold_mode!r}, {state})"
        )


def sums_and_peaks(latent: torch.Tensor, nll: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(4, B) per-graph sums and maxima of (B, n) latent and nll node terms (maxima -inf without nodes)."""
    terms = torch.stack([latent, nll])
    peaks = terms.masked_fill(~valid, float("-inf")).amax(dim=2)
    return torch.cat([terms.sum(dim=2), peaks])


class _GraphTerms(torch.nn.Module):
    """:func:`sums_and_peaks` of a dense flow's node terms as a module's forward, for tracing."""

    def __init__(self, flow: GraphFlow) -> None:
        super().__init__()
        self.flow = flow

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return sums_and_peaks(*self.flow.node_terms(x, valid), valid)


def _check_architecture(hparams: dict[str, Any], state_dict: Any) -> None:
    """The stored weights are those of the stored hyperparameters (checked before anything is built, so a
    file's hyperparameters cannot make loading allocate more than the file holds)."""
    require(
        isinstance(state_dict, dict) and all(isinstance(k, str) for k in state_dict),
        "state_dict must be a dict",
    )
    couplings = {key.split(".")[1] for key in state_dict if key.startswith("couplings.")}
    depth = hparams.get("depth", 2)
    require(len(couplings) == 2 * depth, f"state_dict holds {len(couplings)} couplings for depth {depth!r}")
    widths = {
        tuple(v.shape) for k, v in state_dict.items() if k.endswith("mlp.1.weight") and hasattr(v, "shape")
    }
    hidden = hparams.get("hidden", 64)
    require(
        widths == {(hidden, hidden)},
        f"state_dict's conditioner widths {sorted(widths)} are not hidden={hidden!r}",
    )
    convs = {key.split(".")[4] for key in state_dict if key.startswith("couplings.0.") and ".convs." in key}
    layers = hparams.get("conv_layers", 1)
    require(len(convs) == layers, f"state_dict holds {len(convs)} GATv2 layers for conv_layers={layers!r}")


def held_out_split(
    n: int, groups: np.ndarray | None, fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Kept / held-out indices of ``n`` states, about ``fraction`` held out (at least one, never all).

    Whole episodes are held out when ``groups`` (each state's episode) is known: states within an episode
    are strongly correlated, so a state-level split would make held-out scores optimistic.
    """
    rng = np.random.default_rng(seed)
    if groups is not None and len(np.unique(groups)) >= 2:
        ids = rng.permutation(np.unique(groups))
        n_held = min(len(ids) - 1, max(1, round(fraction * len(ids))))
        held = np.isin(groups, ids[:n_held])
        return np.flatnonzero(~held), np.flatnonzero(held)
    order = rng.permutation(n)
    n_held = min(n - 1, max(1, round(fraction * n)))
    return np.sort(order[n_held:]), np.sort(order[:n_held])


def quantile_thresholds(
    scores: np.ndarray, false_alarm: float, exit_false_alarm: float | None
) -> tuple[float, float]:
    """Enter and exit thresholds at the split-conformal quantiles of held-out familiar ``scores``
    (non-finite ones, e.g. empty crowds, are not part of the calibration); no hysteresis for None."""
    scores = scores[np.isfinite(scores)]
    threshold = conformal_quantile(scores, false_alarm)
    if exit_false_alarm is None:
        return threshold, threshold
    return threshold, min(threshold, conformal_quantile(scores, exit_false_alarm))


def conformal_quantile(scores: np.ndarray, alpha: float) -> float:
    """Split-conformal threshold: a fresh familiar score exceeds it with probability <= alpha."""
    n = len(scores)
    if n == 0:
        raise ValueError("no finite held-out scores to calibrate a quantile threshold on")
    rank = math.ceil((n + 1) * (1.0 - alpha))
    return float(np.sort(scores)[min(rank, n) - 1])
