"""Laplace uncertainty for a trained odometry network, through the library's public API only.

A posterior's S parameter samples (``Posterior.sample_outputs``) give, per relative pose, the epistemic variance of
the predicted mean; the noise is the model's own ``e^s`` (``mha_nll``) or the learned constant noise, or none
(an epistemic-only configuration). The predictive variance is ``epistemic + noise``. Sampled trajectories
compose, per parameter sample, the sampled relative poses ``μ_θ + sqrt(noise_θ)·ε``, where ε is correlated
across frames (per output an AR(1) plus a bias that persists along the path, :class:`NoiseCorrelation`,
fitted by :func:`fit_noise_correlation`), which gives a position spread along the path.

Every per-interval measure is a root mean square over the intervals a corruption hit (``Hits.interval``),
compared with the same intervals undegraded (:func:`summarise`):

- ``error_ratio``: RMS error degraded / nominal;
- ``std_ratio``: RMS predictive std, ``sqrt(mean var)``, degraded / nominal;
- ``epistemic_std_ratio``: the same for the epistemic variance alone;
- ``z_rms``: ``sqrt(mean(e² / var))`` (1 for a calibrated Gaussian).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy import stats
from torch import Tensor

import laplace_toolkit as lt
from laplace_toolkit import metrics

from .data.windows import SequenceTensors
from .evaluate import window_batches
from .geometry import integrate

#: the two block lengths whose summed standardised residuals fit the noise correlation: a short one, and the
#: longest the validation sequences hold (half the longest, up to this many frames)
SHORT_BLOCK, LONG_BLOCK = 10, 200
#: ``summarise``'s ``band_coverage_expected``: these quantiles of a path's coverage if the truth were drawn like
#: the sampled paths (10th percentile, median, 90th)
EXPECTED_QUANTILES = (0.1, 0.5, 0.9)


@dataclass(frozen=True)
class NoiseCorrelation:
    """How one output's standardised noise is correlated along a sampled path, per output (6,):
    ``ε_t = sqrt(1 − β)·a_t + sqrt(β)·b`` with a an AR(1) of coefficient ``rho`` and unit variance, and b ~ N(0, 1)
    drawn once per path, a bias that persists along it (``bias`` = β, its share of the variance); Var ε_t = 1."""

    rho: Tensor
    bias: Tensor

    @classmethod
    def independent(cls, outputs: int = 6) -> "NoiseCorrelation":
        """No correlation across frames (ρ = β = 0)."""
        zero = torch.zeros(outputs, dtype=torch.float64)
        return cls(zero, zero.clone())

    def to_json(self) -> dict[str, list[float]]:
        """``{'rho': [6], 'bias': [6]}`` as lists."""
        return {"rho": self.rho.tolist(), "bias": self.bias.tolist()}


def sample_sequence(posterior: lt.Posterior, seq: SequenceTensors, n_samples: int = 30, window: int = 10,
                    seed: int = 0) -> lt.SampledOutputs:
    """The posterior's per-sample relative poses of ``seq`` over contiguous windows
    (:meth:`lt.Posterior.sample_outputs`, the same S parameter sets in every batch): ``mean`` and
    ``noise_variance`` (S, F−1, 6), the noise the model's own ``e^s`` or the posterior's constant."""
    parts = [posterior.sample_outputs((images, imu), n_samples, seed)
             for (images, imu), _, _ in window_batches(seq, window, 16)]
    return lt.SampledOutputs(torch.cat([p.mean.flatten(1, 2) for p in parts], 1),
                             torch.cat([p.noise_variance.flatten(1, 2) for p in parts], 1))


def ar1_normal(shape: tuple[int, ...], rho: Tensor, gen: torch.Generator) -> Tensor:
    """Standard normal noise (..., T, D) correlated along T as an AR(1) per output d:
    ``ε_0 = η_0``, ``ε_t = ρ_d ε_{t−1} + sqrt(1 − ρ_d²) η_t``, η i.i.d. N(0, 1); ``rho`` (D,)."""
    eta = torch.randn(shape, generator=gen, dtype=torch.float64)
    rho = rho.double()
    out = torch.empty_like(eta)
    out[..., 0, :] = eta[..., 0, :]
    keep = (1 - rho ** 2).sqrt()
    for t in range(1, shape[-2]):
        out[..., t, :] = rho * out[..., t - 1, :] + keep * eta[..., t, :]
    return out


def ar1_block_variance(rho: float, length: int) -> float:
    """``Var(Σ_{t<L} ε_t) / L`` of a unit-variance AR(1) with coefficient ρ: ``1 + 2 Σ_k (1 − k/L) ρ^k``."""
    k = np.arange(1, length)
    return float(1 + 2 * np.sum((1 - k / length) * rho ** k))


def correlated_normal(shape: tuple[int, ...], correlation: NoiseCorrelation, gen: torch.Generator) -> Tensor:
    """Standard normal noise (..., T, D) correlated along T as :class:`NoiseCorrelation` says, per output d:
    ``sqrt(1 − β_d)·a + sqrt(β_d)·b``, a from :func:`ar1_normal`, b (..., 1, D) one draw per path."""
    a = ar1_normal(shape, correlation.rho, gen)
    b = torch.randn((*shape[:-2], 1, shape[-1]), generator=gen, dtype=torch.float64)
    beta = correlation.bias.double()
    return (1 - beta).sqrt() * a + beta.sqrt() * b


def block_variance(rho: float, bias: float, length: int) -> float:
    """``Var(Σ_{t<L} ε_t) / L`` of :class:`NoiseCorrelation`'s noise: ``(1 − β)·ar1_block_variance(ρ, L) + β·L``."""
    return (1 - bias) * ar1_block_variance(rho, length) + bias * length


def _block_target(z: list[Tensor], length: int) -> Tensor:
    """Mean of ``(Σ z)² / L`` over the non-overlapping blocks of L frames, per output (D,)."""
    sums = [s[i:i + length].sum(0) for s in z for i in range(0, len(s) - length + 1, length)]
    return (torch.stack(sums).double() ** 2).mean(0) / length


#: the grids :func:`fit_noise_correlation` searches
_RHO_GRID = np.linspace(0.0, 0.999, 400)
_BIAS_GRID = np.linspace(0.0, 0.9, 181)


def fit_noise_correlation(z: list[Tensor], short: int = SHORT_BLOCK, long: int = LONG_BLOCK) -> NoiseCorrelation:
    """Per output, the (ρ, β) of :class:`NoiseCorrelation` whose :func:`block_variance` best matches, in log, the
    mean of ``(Σ z)² / L`` over non-overlapping blocks of the standardised residuals ``z`` (one (T, D) tensor
    per sequence, ``r / sqrt(var)``) at two lengths: ``short`` and the longest the sequences hold (half the
    longest sequence, at most ``long``). The short block fixes the AR(1)'s reach, the long one the bias that
    persists along a path, which an AR(1) alone cannot give (its block variance stops growing at
    ``(1 + ρ)/(1 − ρ)``). With too short sequences for two lengths, the AR(1) alone at the one length they hold
    (half the longest sequence, at least 2)."""
    if not z:
        return NoiseCorrelation.independent()
    longest = max(2, min(long, max(len(s) for s in z) // 2))
    lengths = [longest] if longest < 2 * short else [short, longest]
    targets = np.stack([_block_target(z, n).numpy() for n in lengths])  # (L, D)
    ar1 = np.array([[ar1_block_variance(r, n) for r in _RHO_GRID] for n in lengths])  # (L, R)
    biases = _BIAS_GRID if len(lengths) == 2 else np.zeros(1)
    n = np.array(lengths, dtype=np.float64)
    # model (B, L, R): (1 − β)·AR1 + β·L
    model = (1 - biases)[:, None, None] * ar1[None] + biases[:, None, None] * n[None, :, None]
    rho, bias = [], []
    for d in range(targets.shape[1]):
        err = ((np.log(model) - np.log(np.maximum(targets[:, d], 1e-12))[None, :, None]) ** 2).sum(1)  # (B, R)
        i, j = np.unravel_index(np.argmin(err), err.shape)
        rho.append(_RHO_GRID[j])
        bias.append(biases[i])
    return NoiseCorrelation(torch.tensor(rho, dtype=torch.float64), torch.tensor(bias, dtype=torch.float64))


@dataclass
class SequenceUncertainty:
    """Samples and summaries of one sequence under one condition.

    ``samples``: the sampled relative poses and their noise variance, each (S, F−1, 6) (zero noise for an
    epistemic-only configuration, :func:`sample_sequence`); ``hits`` (F−1,): the intervals the condition's
    corruption touched (all True when nominal); ``correlation``: the noise's correlation across frames in
    the sampled trajectories (None: independent).
    """

    name: str
    condition: str
    samples: lt.SampledOutputs
    targets: Tensor
    hits: Tensor
    seed: int = 0
    correlation: NoiseCorrelation | None = None
    _trajectories: np.ndarray | None = field(default=None, init=False, repr=False)

    @property
    def trajectories(self) -> np.ndarray:
        """Sampled trajectories (S, F, 4, 4): ``integrate(μ_θ + sqrt(noise_θ)·ε)``, ε from
        :func:`correlated_normal`."""
        if self._trajectories is None:
            gen = torch.Generator().manual_seed(self.seed)
            noise = self.samples.noise_variance.double()
            eps = correlated_normal(tuple(noise.shape), self.correlation or NoiseCorrelation.independent(), gen)
            self._trajectories = integrate(self.samples.mean.double() + noise.sqrt() * eps).numpy()
        return self._trajectories

    @property
    def mean(self) -> Tensor:
        """Mean of the sampled relative poses (F−1, 6)."""
        return self.samples.mean.mean(0)

    @property
    def epistemic(self) -> Tensor:
        """Variance of the sampled relative poses (F−1, 6)."""
        return self.samples.mean.var(0)

    @property
    def variance(self) -> Tensor:
        """Predictive variance (F−1, 6): epistemic + mean noise."""
        return self.epistemic + self.samples.noise_variance.mean(0)

    @property
    def std(self) -> Tensor:
        """Predictive std ``(F−1, 6)``: ``sqrt(variance)``."""
        return self.variance.sqrt()

    @property
    def error(self) -> Tensor:
        """Absolute error of the predictive mean ``(F−1, 6)``: ``|mean − targets|``."""
        return (self.mean - self.targets).abs()

    def position_mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean (F, 3) and std (F, 3) of the sampled trajectories' positions."""
        p = self.trajectories[:, :, :3, 3]
        return p.mean(0), p.std(0, ddof=1)

    def ground_truth_positions(self) -> np.ndarray:
        """(F, 3): the targets integrated from the identity, the frame the sampled paths start in."""
        return integrate(self.targets.double()).numpy()[:, :3, 3]

    def band_coverage(self, k: float = 2.0) -> float:
        """Fraction of frames 1 … F−1 whose ground-truth position (x, z) lies inside the S sampled x-z positions'
        ±kσ prediction ellipse (:func:`ellipse_coverage`: the radius that holds a truth drawn like the samples
        with the Gaussian ±kσ ellipse's probability, 86.5 % for k = 2)."""
        p = self.trajectories[:, 1:, :3, 3][..., [0, 2]]
        return ellipse_coverage(p, self.ground_truth_positions()[1:][:, [0, 2]], k)

    def expected_band_coverage(self, k: float = 2.0) -> np.ndarray:
        """(S,): the coverage :meth:`band_coverage` would give if the truth were drawn like the sampled paths:
        each sampled path in turn as the ground truth, inside the band of the other S − 1. Its spread is what
        the band itself says one path's coverage may be (with errors that persist along a path, a calibrated
        band holds a whole path or misses much of it)."""
        p = self.trajectories[:, 1:, :3, 3][..., [0, 2]]
        return np.array([ellipse_coverage(np.delete(p, s, 0), p[s], k) for s in range(len(p))])

    def end_position(self) -> tuple[float, float]:
        """(std, error) at the last frame: ``sqrt(trace Σ_end)`` of the sampled positions and
        ``‖mean − ground truth‖``, in metres."""
        mean, std = self.position_mean_std()
        return float(np.linalg.norm(std[-1])), float(np.linalg.norm(mean[-1] - self.ground_truth_positions()[-1]))


def prediction_radius(samples: int, k: float = 2.0) -> float:
    """The radius r of the 2-D ellipse ``(x − m)ᵀ C⁻¹ (x − m) ≤ r²`` around the mean m and covariance C (ddof 1)
    of ``samples`` Gaussian draws that holds one more draw of the same Gaussian with the probability of its ±kσ
    ellipse, ``1 − e^{−k²/2}`` (86.5 % for k = 2): ``r² = (S+1)/S · 2(S−1)/(S−2) · F⁻¹(1 − e^{−k²/2}; 2, S−2)``
    (Hotelling's T² of a new observation). It exceeds k (2.53 for S = 10, 2.15 for S = 30) because m and C are
    estimated: with r = k, 10 samples hold a new draw with probability 0.74."""
    if samples < 3:
        raise ValueError(f"a prediction ellipse needs at least 3 samples, got {samples}")
    s = samples
    return float(np.sqrt((s + 1) / s * 2 * (s - 1) / (s - 2) * stats.f.ppf(1 - np.exp(-k * k / 2), 2, s - 2)))


def ellipse_coverage(paths: np.ndarray, truth: np.ndarray, k: float = 2.0) -> float:
    """Fraction of the F frames where ``truth`` (F, 2) lies inside the prediction ellipse of ``paths`` (S, F, 2):
    ``(g − m)ᵀ C⁻¹ (g − m) ≤ r²``, m and C the paths' mean and covariance per frame, r
    :func:`prediction_radius` (S, k), so that a truth drawn like the paths is inside with probability
    ``1 − e^{−k²/2}``."""
    m = paths.mean(0)
    c = paths - m
    cov = np.einsum("sni,snj->nij", c, c) / (len(paths) - 1) + 1e-12 * np.eye(2)
    d = truth - m
    return float(np.mean(np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d) <= prediction_radius(len(paths), k) ** 2))


def rms(x: Tensor) -> Tensor:
    """Root mean square over the first axis: (n, D) → (D,)."""
    return x.double().pow(2).mean(0).sqrt()


def interval_measures(mean: Tensor, variance: Tensor, epistemic: Tensor, targets: Tensor) -> dict[str, list[float]]:
    """Per output, over n intervals (all (n, 6)): ``rms_error`` = RMS(μ − y), ``rms_std`` = sqrt(mean var),
    ``rms_epistemic_std`` = sqrt(mean epistemic), ``z_rms`` = sqrt(mean((μ − y)² / var))."""
    e = (mean - targets).double()
    return {"rms_error": rms(e).tolist(), "rms_std": variance.double().mean(0).sqrt().tolist(),
            "rms_epistemic_std": epistemic.double().mean(0).sqrt().tolist(),
            "z_rms": (e ** 2 / variance.double()).mean(0).sqrt().tolist()}


def _ratio(a: list[float], b: list[float]) -> list[float]:
    return [x / y if y > 0 else float("nan") for x, y in zip(a, b)]


def band_verdict(coverage: float, expected: Sequence[float]) -> str:
    """Where a path's band coverage lies against the band's own :data:`EXPECTED_QUANTILES` ``(q10, median, q90)``
    of it: ``"narrow"`` below q10, ``"wide"`` above q90, else ``"inside"`` (compared unrounded: 0.999 against a
    q90 of 0.998 is wide). Where q90 is 1, as it is for most paths (their errors persist, so the band's own
    sampled paths mostly lie inside it throughout), a band too wide still reads ``"inside"``: the end-of-path
    std / error ratio is the measure of that."""
    low, _, high = expected
    return "narrow" if coverage < low else "wide" if coverage > high else "inside"


def summarise(items: list[SequenceUncertainty], nominal: list[SequenceUncertainty] | None = None,
              on: list[Tensor] | None = None, paths: bool = True) -> dict:
    """Metrics over the hit intervals of ``items`` (pooled over sequences; ``on``: other interval masks, one
    per item): :func:`interval_measures`, Spearman(|error|, std), NLL, miscalibration; with ``paths`` the
    whole-path figures per sequence (``band_coverage``; ``band_coverage_expected``, the
    :data:`EXPECTED_QUANTILES` of :meth:`SequenceUncertainty.expected_band_coverage`; ``band_verdict``, the first
    against the second by :func:`band_verdict`; and the means over
    sequences of ``end_position_std`` and ``end_position_error``). With ``nominal`` (the same sequences
    undegraded) also, on the same intervals, the ratios ``error_ratio``, ``std_ratio``,
    ``epistemic_std_ratio`` (degraded / nominal, per output) and ``nominal_z_rms``."""
    masks = on if on is not None else [u.hits for u in items]

    def _cat(group: list[SequenceUncertainty], attr: str) -> Tensor:
        return torch.cat([getattr(u, attr)[m] for u, m in zip(group, masks)])

    mean, var, tgt = _cat(items, "mean"), _cat(items, "variance"), _cat(items, "targets")
    out: dict = {
        "intervals": int(sum(int(m.sum()) for m in masks)),
        **interval_measures(mean, var, _cat(items, "epistemic"), tgt),
        "spearman": metrics.error_std_spearman(mean, var, tgt, per_dim=True).tolist(),
        "nll": float(metrics.gaussian_nll(mean, var, tgt)),
        "miscalibration": float(metrics.miscalibration_area(mean, var, tgt)),
    }
    if paths:
        ends = np.array([u.end_position() for u in items])
        out["band_coverage"] = {u.name: u.band_coverage() for u in items}
        out["band_coverage_expected"] = {u.name: np.quantile(u.expected_band_coverage(), EXPECTED_QUANTILES).tolist()
                                         for u in items}
        out["band_verdict"] = {n: band_verdict(c, out["band_coverage_expected"][n])
                               for n, c in out["band_coverage"].items()}
        out["end_position_std"], out["end_position_error"] = float(ends[:, 0].mean()), float(ends[:, 1].mean())
        out["end_position"] = {u.name: {"std": float(s), "error": float(e)} for u, (s, e) in zip(items, ends)}
    if nominal is not None:
        base = interval_measures(_cat(nominal, "mean"), _cat(nominal, "variance"), _cat(nominal, "epistemic"),
                                 _cat(nominal, "targets"))
        out["error_ratio"] = _ratio(out["rms_error"], base["rms_error"])
        out["std_ratio"] = _ratio(out["rms_std"], base["rms_std"])
        out["epistemic_std_ratio"] = _ratio(out["rms_epistemic_std"], base["rms_epistemic_std"])
        out["nominal_z_rms"] = base["z_rms"]
    return out
