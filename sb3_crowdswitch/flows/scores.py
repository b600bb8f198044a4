"""The registries of what an administrator's score is made of: score modes and normalisations.

A **score mode** is a per-pedestrian term computed from the flow's outputs; a **normalisation** combines a
crowd's terms into one score. ``DecisionConfig(score_mode=..., normalize=...)`` picks one of each by name.
Each is one decorated function; registering it is all it takes for the administrator to compute, calibrate,
save and load it (the calibration keeps every mode's per-crowd sums and maxima, so the choice can be changed
on a fitted administrator with ``configure``). A new score mode is part of the fit's stored calibration:
administrator files saved before it was registered lack its sums and must be refitted.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from sb3_crowdswitch.flows.flow import GraphFlow

#: one crowd's node statistics for a score mode: (mean, spread) of its term per pedestrian in the training data
NodeStats = tuple[float, float]


@dataclass(frozen=True)
class ScoreMode:
    """A registered per-pedestrian term.

    :param name: the ``score_mode`` name.
    :param term: ``(latent, log_det) -> term``, all (B, n) tensors: ``latent`` is ``-log N(f(x); 0, I)`` per
        node, ``log_det`` the flow's log-determinant per node (both 0 on padding, which the term must keep 0).
    :param observation_units: add the standardisation's log-determinant per pedestrian (in float64, after
        the network), so the term is a density of the observation's units rather than of standardised ones.
    """

    name: str
    term: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    observation_units: bool = False


#: name -> score mode, in registration order (the order of the stored calibration sums)
SCORE_MODES: dict[str, ScoreMode] = {}
#: name -> ``(total, peak, count, stats) -> scores``: per-crowd sums and maxima of the mode's term, the
#: crowd's pedestrian count and the mode's :data:`NodeStats`, all float64 (B,) arrays (empty crowds are
#: replaced by ``empty_score`` afterwards, whatever the function returns for them)
NORMALIZATIONS: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray, NodeStats], np.ndarray]] = {}


def score_mode(name: str, *, observation_units: bool = False):
    """Register the decorated ``(latent, log_det) -> (B, n) term`` function as score mode ``name``."""

    def register(term: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]):
        if name in SCORE_MODES:
            raise ValueError(f"score mode {name!r} is already registered")
        SCORE_MODES[name] = ScoreMode(name, term, observation_units)
        return term

    return register


def normalization(name: str):
    """Register the decorated ``(total, peak, count, stats) -> scores`` function as normalisation ``name``."""

    def register(combine):
        if name in NORMALIZATIONS:
            raise ValueError(f"normalisation {name!r} is already registered")
        NORMALIZATIONS[name] = combine
        return combine

    return register


@score_mode("latent")
def latent_term(latent: torch.Tensor, log_det: torch.Tensor) -> torch.Tensor:
    """Eq. 10 of the paper: ``-log p_Z(f(s))``, the prior's negative log-density of the latent code."""
    return latent


@score_mode("nll", observation_units=True)
def nll_term(latent: torch.Tensor, log_det: torch.Tensor) -> torch.Tensor:
    """The full ``-log p_X(s)``: eq. 10 plus the flow's log-determinant (and the standardisation's)."""
    return latent - log_det


@normalization("sum")
def sum_scores(total: np.ndarray, peak: np.ndarray, count: np.ndarray, stats: NodeStats) -> np.ndarray:
    """The sum over pedestrians (the paper); grows with the crowd."""
    return total


@normalization("node")
def mean_scores(total: np.ndarray, peak: np.ndarray, count: np.ndarray, stats: NodeStats) -> np.ndarray:
    """The mean per pedestrian."""
    return total / count


@normalization("zstat")
def zstat_scores(total: np.ndarray, peak: np.ndarray, count: np.ndarray, stats: NodeStats) -> np.ndarray:
    """``(tau - N m) / (sqrt(N) s)`` with the per-pedestrian mean ``m`` and spread ``s`` of the training
    terms: equal mean and spread across crowd sizes (for the latent score under the model, the chi-square
    z-statistic)."""
    mean, spread = stats
    return (total - count * mean) / (np.sqrt(count) * spread)


@normalization("max")
def max_scores(total: np.ndarray, peak: np.ndarray, count: np.ndarray, stats: NodeStats) -> np.ndarray:
    """The largest per-pedestrian term: a crowd is as unfamiliar as its least familiar pedestrian, judged in
    the context of the others through the GATv2 couplings."""
    return peak


def calibration_keys() -> tuple[str, ...]:
    """The per-crowd arrays a calibration split holds: every mode's sums, then its maxima, then the counts."""
    return (*SCORE_MODES, *(f"{name}_max" for name in SCORE_MODES), "count")


def sums_and_peaks(latent: torch.Tensor, log_det: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """(2M, B): per-crowd sums, then maxima (-inf without nodes), of the M registered modes' terms, from (B, n)
    per-node ``latent`` and ``log_det`` (0 on padding) and the (B, n) bool ``valid`` (None: no padding)."""
    terms = torch.stack([mode.term(latent, log_det) for mode in SCORE_MODES.values()])
    peaks = (terms if valid is None else terms.masked_fill(~valid, float("-inf"))).amax(dim=2)
    return torch.cat([terms.sum(dim=2), peaks])


def crowd_sums(terms: np.ndarray, counts: np.ndarray, log_std: float) -> dict[str, np.ndarray]:
    """:func:`sums_and_peaks`' (2M, B) float64 output as the named per-crowd arrays of
    :func:`calibration_keys`, with the standardisation's per-pedestrian log-determinant ``log_std`` added to
    the modes in observation units (:func:`mode_sums` of every mode)."""
    sums, peaks = {}, {}
    for name in SCORE_MODES:
        sums[name], peaks[f"{name}_max"] = mode_sums(terms, counts, log_std, name)
    return {**sums, **peaks, "count": counts}


def mode_sums(
    terms: np.ndarray, counts: np.ndarray, log_std: float, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """One score mode's per-crowd sums and maxima, (B,) each, from :func:`sums_and_peaks`' (2M, B) float64
    output (in observation units where the mode is)."""
    k = list(SCORE_MODES).index(name)
    total, peak = terms[k], terms[len(SCORE_MODES) + k]
    if SCORE_MODES[name].observation_units:
        total, peak = total + counts * log_std, peak + log_std
    return total, peak


def empty_terms(batch: int) -> np.ndarray:
    """:func:`sums_and_peaks`' output for ``batch`` crowds without pedestrians: sums 0, maxima -inf."""
    terms = np.zeros((2 * len(SCORE_MODES), batch))
    terms[len(SCORE_MODES) :] = -np.inf
    return terms


def normalised(
    sums: dict[str, np.ndarray], score_mode: str, normalize: str, stats: NodeStats, empty_score: float
) -> np.ndarray:
    """Scores of crowds from their per-crowd arrays; ``empty_score`` where a crowd has no pedestrian."""
    total, peak = sums[score_mode], sums[f"{score_mode}_max"]
    return combined(total, peak, sums["count"], normalize, stats, empty_score)


def combined(
    total: np.ndarray,
    peak: np.ndarray,
    count: np.ndarray,
    normalize: str,
    stats: NodeStats,
    empty_score: float,
) -> np.ndarray:
    """Scores of crowds from one mode's per-crowd sums and maxima and the pedestrian counts, by the named
    normalisation; ``empty_score`` where a crowd has no pedestrian."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = NORMALIZATIONS[normalize](total, peak, count, stats)
    return np.where(count > 0, out, empty_score)


class CrowdTerms(torch.nn.Module):
    """:func:`sums_and_peaks` of a dense flow's node terms as a module's forward, for tracing (``valid`` None:
    crowds without padding)."""

    def __init__(self, flow: GraphFlow) -> None:
        super().__init__()
        self.flow = flow
        self.training = False  # this wrapper's own flag: the flow's mode is its own

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        return sums_and_peaks(*self.flow.latent_terms(x, valid), valid)
