"""The statistics the reports pool over tasks and seeds, after Agarwal et al. (NeurIPS 2021,
"Deep RL at the Edge of the Statistical Precipice") with their `rliable` package: the
interquartile mean (IQM) and mean of normalised scores with stratified-bootstrap intervals,
the probability of improvement, performance profiles; and the seeds a two-sample t-test needs
to detect a given gain.

Scores are [runs, tasks] arrays (a task's runs are its seeds). Every bootstrap starts from the
same fixed seed, so a report is the same on every run.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

LEVEL = 0.95
BOOTSTRAP_SEED = 0
# Bootstrap replications: rliable's default for profiles; its resampling loop runs in Python
# (~0.5 ms a replication here), and 2000 fix an interval's ends to about +-0.01 of a
# normalised score.
REPS = 2_000


def _estimates(*args, **kwargs):
    """rliable's get_interval_estimates from a fixed seed. Its stratified resampling draws
    from numpy's global generator (np.random.choice), whatever random state it is given, so
    that generator is seeded for the call and put back as it was after it."""
    from rliable import library

    reps = kwargs.pop("reps") or REPS  # read at each call: a test may lower it
    saved = np.random.get_state()  # noqa: NPY002 (the legacy generator is the one rliable draws from)
    np.random.seed(BOOTSTRAP_SEED)  # noqa: NPY002
    try:
        with warnings.catch_warnings():  # arch's deprecation of the RandomState rliable passes
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            return library.get_interval_estimates(
                *args, reps=reps, confidence_interval_size=LEVEL,
                random_state=np.random.RandomState(BOOTSTRAP_SEED), **kwargs)
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def iqm(scores: np.ndarray) -> float:
    from rliable import metrics

    return float(metrics.aggregate_iqm(scores))


def mean(scores: np.ndarray) -> float:
    from rliable import metrics

    return float(metrics.aggregate_mean(scores))


def interval(scores: np.ndarray, aggregate, reps: int | None = None) -> tuple[float, float, float]:
    """(point estimate, low, high): `aggregate` ([runs, tasks] -> float) of `scores` and its
    95% stratified-bootstrap interval (runs resampled within each task)."""
    point, ci = _estimates({"x": scores}, lambda s: np.array([aggregate(s)]), reps=reps)
    return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's metrics.probability_of_improvement (per task the Mann-Whitney U statistic
    over n_x n_y: the chance that a run of X scores more than a run of Y, ties counting half;
    averaged over tasks) without its per-task scipy call, ~100x slower inside a bootstrap."""
    pairs = x[:, None, :] - y[None, :, :]
    return float(np.mean((pairs > 0).mean(axis=(0, 1)) + 0.5 * (pairs == 0).mean(axis=(0, 1))))


def improvement(x: np.ndarray, y: np.ndarray, reps: int | None = None) -> tuple[float, float, float]:
    """P(X > Y) of [runs, tasks] scores and its 95% stratified-bootstrap interval (each
    algorithm's runs resampled within each task, independently)."""
    point, ci = _estimates({"x": [x, y]}, lambda a, b: np.array([probability_of_improvement(a, b)]),
                           reps=reps)
    return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


MIN_INTERVAL_RUNS = 3  # fewer a side: a bootstrap over the runs has almost nothing to resample


def improvement_text(x, y) -> str:
    """P(a run of X beats one of Y) on one task, for a table: with its 95% interval, or with
    the number of run pairs it counts where an interval would mislead: a side with fewer than
    MIN_INTERVAL_RUNS runs, every pair falling one way (the percentile bootstrap cannot leave 0
    or 1 then, and "[1.00, 1.00]" would read as certainty), or an interval that is a point
    (every run tied: "0.50 [0.50, 0.50]")."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    point, low, high = improvement(x[:, None], y[:, None])
    if min(len(x), len(y)) < MIN_INTERVAL_RUNS or point in (0.0, 1.0) or low == high:
        return f"{point:.2f} ({len(x) * len(y)} pairs)"
    return f"{point:.2f} [{low:.2f}, {high:.2f}]"


def profile(scores: np.ndarray, taus: np.ndarray, reps: int | None = None) -> np.ndarray:
    """[3, len(taus)]: the performance profile of [runs, tasks] scores (the fraction of all
    runs whose score exceeds each tau) and its 95% stratified-bootstrap band: rliable's
    create_performance_profile, with a seeded bootstrap (it takes no random state)."""
    from rliable import library

    point, ci = _estimates({"x": scores}, lambda s: library.score_distributions(s, taus), reps=reps)
    return np.stack([point["x"], ci["x"][0], ci["x"][1]])


def iqm_curve(scores: np.ndarray, reps: int | None = None) -> np.ndarray:
    """[3, T]: the IQM over runs and tasks of [runs, tasks, T] scores at each of the T points,
    and its 95% stratified-bootstrap interval."""
    from scipy import stats

    def per_point(s):
        return stats.trim_mean(s.reshape(-1, s.shape[2]), 0.25, axis=0)

    point, ci = _estimates({"x": scores}, per_point, reps=reps)
    return np.stack([point["x"], ci["x"][0], ci["x"][1]])


def power(n: int, effect: float, sd: float, alpha: float = 0.05) -> float:
    """The power of a two-sided two-sample t-test with n runs a side to detect a difference of
    the means `effect` when both sides' standard deviation is `sd`."""
    from scipy import stats

    if sd == 0:
        return 1.0 if effect else alpha
    dof = 2 * n - 2
    shift = abs(effect) / sd * math.sqrt(n / 2)
    critical = stats.t.ppf(1 - alpha / 2, dof)
    return float(stats.nct.sf(critical, dof, shift) + stats.nct.cdf(-critical, dof, shift))


def seeds_needed(effect: float, sd: float, target: float = 0.8, most: int = 1000) -> int | None:
    """The fewest runs a side (>= 2) that detect `effect` with `target` power at alpha 0.05;
    None if more than `most` would be needed."""
    for n in range(2, most + 1):
        if power(n, effect, sd) >= target:
            return n
    return None
