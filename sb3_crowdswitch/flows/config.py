"""The administrator's configuration: what the network is, how it is trained and how it decides.

Three frozen dataclasses, one per concern, held together by :class:`AdministratorConfig`:

- :class:`NetworkConfig`: which pedestrians are nodes and what the flow computes on them (changing it needs a
  refit);
- :class:`TrainingConfig`: how the flow is fitted (changing it needs a refit);
- :class:`DecisionConfig`: how the fitted flow's node terms become a score and a switch (changing it needs no
  refit: :meth:`~sb3_crowdswitch.flows.administrator.FlowAdministrator.configure`).

Where a decision value comes from, highest precedence first:

1. a shield's own ``threshold`` / ``exit_threshold`` / ``min_dwell`` arguments
   (:meth:`~sb3_crowdswitch.shield.HysteresisSwitch.from_administrator`), for that shield only;
2. :meth:`FlowAdministrator.configure(**values) <sb3_crowdswitch.flows.administrator.FlowAdministrator.configure>`
   on a fitted administrator: a copy with those values, its thresholds recomputed from the stored fit;
3. the values given when the administrator is built (``FlowAdministrator(setting, **values)``; the recipes of
   ``zoo/hyperparams/flow.yml`` and a preset's ``flow_overrides`` reach the administrator this way);
4. the named setting's values (:data:`~sb3_crowdswitch.flows.administrator.SETTINGS`);
5. the field defaults below.

A saved administrator stores every value of its configuration, so loading it reproduces levels 3-5 exactly.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from sb3_crowdswitch.flows.data import FEATURE_MAPS
from sb3_crowdswitch.flows.scores import NORMALIZATIONS, SCORE_MODES

BACKENDS = ("dense", "pyg")
THRESHOLD_MODES = ("mean", "quantile")


def _coerce(value: Any, kind: Any, name: str) -> Any:
    """``value`` as the field type ``kind`` (``int``, ``float``, ``bool``, ``str`` or ``X | None``); numbers
    from YAML or numpy are accepted where they are exact (an int for a float field, a numpy integer for an
    int field), anything else is a TypeError naming the field."""
    if isinstance(kind, types.UnionType):  # ``X | None``
        if value is None:
            return None
        (kind,) = (k for k in typing.get_args(kind) if k is not type(None))
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise TypeError(f"{name} must be {getattr(kind, '__name__', kind)}, got {value!r}")
    return kind(value)


class _Checked:
    """Casts every field to its annotated type on construction (a frozen dataclass's ``__post_init__``)."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for item in dataclasses.fields(self):  # type: ignore[arg-type]
            value = _coerce(getattr(self, item.name), hints[item.name], item.name)
            object.__setattr__(self, item.name, value)
        self._check()

    def _check(self) -> None:
        """Range checks beyond the types (subclasses)."""

    def replace(self, **values: Any):
        """A copy with ``values`` changed (checked like a new one)."""
        return dataclasses.replace(self, **values)  # type: ignore[type-var]


def _choice(value: str, known: Any, name: str) -> None:
    if value not in known:
        raise ValueError(f"{name} must be one of {tuple(known)}, got {value!r}")


@dataclass(frozen=True)
class NetworkConfig(_Checked):
    """The flow and the graph it sees.

    :param features: node features, ``"logpolar"`` (log distance, bearing, radial and tangential velocity) or
        ``"cartesian"`` (px, py, vx, vy); both bijections of a pedestrian's position and velocity.
    :param sensing_radius: only pedestrians within this distance (m) of the robot are nodes, for fitting and
        scoring alike; None takes the whole crowd.
    :param depth: coupling blocks (2 couplings each).
    :param hidden: width of the GATv2 conditioners.
    :param heads: attention heads per GATv2 layer.
    :param conv_layers: GATv2 layers per conditioner.
    :param scale_clamp: bound on each coupling's log-scale (``c * tanh(s / c)``).
    :param share_conditioner: one GATv2 net for scale and shift per coupling; False = the paper's two nets.
    :param backend: ``"dense"`` evaluates each GATv2Conv on the padded (B, n, n) attention with its own
        parameters; ``"pyg"`` runs ``GATv2Conv.forward`` on a batched ``edge_index``. Same scores (tested).
    """

    features: str = "logpolar"
    sensing_radius: float | None = None
    depth: int = 2
    hidden: int = 64
    heads: int = 4
    conv_layers: int = 1
    scale_clamp: float = 2.0
    share_conditioner: bool = True
    backend: str = "dense"

    def _check(self) -> None:
        _choice(self.features, FEATURE_MAPS, "features")
        _choice(self.backend, BACKENDS, "backend")
        radius = self.sensing_radius
        if radius is not None and not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"sensing_radius must be a positive distance or None, got {radius!r}")
        if min(self.depth, self.hidden, self.heads, self.conv_layers) < 1:
            raise ValueError("depth, hidden, heads and conv_layers must be >= 1")


@dataclass(frozen=True)
class TrainingConfig(_Checked):
    """Maximum-likelihood fit of the flow.

    :param noise_std: Gaussian noise on the standardised features while training (a dequantisation: most
        pedestrians walk at exactly v_pref, a circle the density could otherwise spike on).
    :param learning_rate: Adam learning rate.
    :param weight_decay: Adam weight decay.
    :param batch_size: crowd states per gradient step.
    :param max_epochs: upper bound on training epochs.
    :param patience: epochs without a better held-out loss before training stops (best weights are kept).
    :param val_fraction: share of the data held out (whole episodes for Minari data) for early stopping and the
        quantile thresholds.
    :param max_grad_norm: gradient-norm clip.
    :param seed: seed of the initialisation, the split, the shuffling and the noise.
    """

    noise_std: float = 0.02
    learning_rate: float = 3e-3
    weight_decay: float = 0.0
    batch_size: int = 256
    max_epochs: int = 100
    patience: int = 12
    val_fraction: float = 0.25
    max_grad_norm: float = 10.0
    seed: int = 0

    def _check(self) -> None:
        if self.noise_std < 0 or self.batch_size < 1 or self.max_epochs < 1 or self.patience < 1:
            raise ValueError("noise_std must be >= 0 and batch_size, max_epochs, patience >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class DecisionConfig(_Checked):
    """How node terms become a score, and the score a switch.

    :param score_mode: the per-pedestrian term (:data:`~sb3_crowdswitch.flows.scores.SCORE_MODES`):
        ``"latent"`` (eq. 10) or ``"nll"`` (the full density).
    :param normalize: how a crowd's terms combine (:data:`~sb3_crowdswitch.flows.scores.NORMALIZATIONS`):
        ``"sum"``, ``"node"``, ``"zstat"`` or ``"max"``.
    :param threshold_mode: ``"mean"`` of the training scores (the paper) or ``"quantile"``: the split-conformal
        ``1 - false_alarm`` quantile of the held-out scores.
    :param false_alarm: target share of familiar states above the threshold (quantile mode).
    :param exit_false_alarm: share of familiar states above the exit threshold (>= ``false_alarm``); None for
        no hysteresis.
    :param min_dwell: steps a shield stays on the fallback once it takes over (1 = memoryless).
    :param empty_score: score of a crowd without pedestrians (within ``sensing_radius``).
    :param obstacle_score: score floor of a state with a static obstacle edge in range.
    """

    score_mode: str = "nll"
    normalize: str = "zstat"
    threshold_mode: str = "quantile"
    false_alarm: float = 0.05
    exit_false_alarm: float | None = None
    min_dwell: int = 1
    empty_score: float = -math.inf
    obstacle_score: float = math.inf

    def _check(self) -> None:
        _choice(self.score_mode, SCORE_MODES, "score_mode")
        _choice(self.normalize, NORMALIZATIONS, "normalize")
        _choice(self.threshold_mode, THRESHOLD_MODES, "threshold_mode")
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


SECTIONS = {"network": NetworkConfig, "training": TrainingConfig, "decision": DecisionConfig}
#: each flat option name -> its section
FIELD_SECTIONS = {item.name: section for section, cls in SECTIONS.items() for item in dataclasses.fields(cls)}
DECISION_FIELDS = tuple(item.name for item in dataclasses.fields(DecisionConfig))


@dataclass(frozen=True)
class AdministratorConfig:
    """Everything that defines an administrator: the name of the setting it started from and its three parts.

    :param setting: the named setting the values were taken from (a label; the values are in the parts).
    :param network: the flow and its graph.
    :param training: the fit.
    :param decision: score and switch.
    """

    setting: str = "calibrated"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)

    @classmethod
    def from_values(cls, setting: str, values: Mapping[str, Any]) -> AdministratorConfig:
        """The configuration from flat option names (those of :meth:`to_hparams`, all optional: a missing one
        takes its field default).

        :raises ValueError: an unknown option name, or a value out of range.
        :raises TypeError: a value of the wrong type.
        """
        unknown = sorted(set(values) - set(FIELD_SECTIONS))
        if unknown:
            raise ValueError(f"unknown administrator option(s) {unknown}; known: {sorted(FIELD_SECTIONS)}")
        parts = {
            section: kind(**{k: v for k, v in values.items() if FIELD_SECTIONS[k] == section})
            for section, kind in SECTIONS.items()
        }
        return cls(setting=_coerce(setting, str, "setting"), **parts)

    def to_hparams(self) -> dict[str, Any]:
        """Flat option names -> values, with ``setting`` (what administrator files store)."""
        return {
            "setting": self.setting,
            **dataclasses.asdict(self.decision),
            **dataclasses.asdict(self.network),
            **dataclasses.asdict(self.training),
        }

    def replace(self, **values: Any) -> AdministratorConfig:
        """A copy with flat options changed, each in its own part."""
        unknown = sorted(set(values) - set(FIELD_SECTIONS))
        if unknown:
            raise ValueError(f"unknown administrator option(s) {unknown}; known: {sorted(FIELD_SECTIONS)}")
        parts = {}
        for section in SECTIONS:
            changed = {k: v for k, v in values.items() if FIELD_SECTIONS[k] == section}
            if changed:
                parts[section] = getattr(self, section).replace(**changed)
        return dataclasses.replace(self, **parts)


class Configured:
    """What an object holding an :class:`AdministratorConfig` in ``self.config`` shows of it: its parts as
    properties and each field, read-only, by its flat name (``admin.min_dwell`` is
    ``admin.config.decision.min_dwell``); a new value goes through a new configuration."""

    config: AdministratorConfig

    @property
    def setting(self) -> str:
        return self.config.setting

    @property
    def network(self) -> NetworkConfig:
        return self.config.network

    @property
    def training(self) -> TrainingConfig:
        return self.config.training

    @property
    def decision(self) -> DecisionConfig:
        return self.config.decision

    def __getattr__(self, name: str) -> Any:
        # only reached when normal lookup fails: the configuration's fields by their flat names
        section = FIELD_SECTIONS.get(name)
        config = self.__dict__.get("config")
        if section is None or config is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(getattr(config, section), name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name in FIELD_SECTIONS:
            raise AttributeError(f"{name} is part of the configuration: use configure({name}=...) instead")
        super().__setattr__(name, value)
