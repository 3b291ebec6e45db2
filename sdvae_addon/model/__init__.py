"""The SDVAE detail model: networks, training, the latent prior, checkpoints, fast decoding."""

import math

from ..errors import ShapeError

AGE_MIN, AGE_MAX = 16.0, 68.0  # the trained age range in years; codes normalise it to [-1, 1]
AGE_LIMITS_YEARS = (0.0, 120.0)  # the ages any tool accepts (outside the trained range it extrapolates)
# A sampled identity is decoded at this state (neutral, the corpus' median age: 43, mean 41) and moved from there
# by a residual edit (`runtime.DetailRuntime.generate`), as a map from a file is: the edit head's ±30 years of
# training reach the whole trained range from here.
REFERENCE_AGE = 42.0


def normalise_age(age_years):
    """Age in years -> [-1, 1] over the trained range [16, 68] (linear; extrapolates outside); numpy or torch."""
    return (age_years - AGE_MIN) / (AGE_MAX - AGE_MIN) * 2.0 - 1.0


def check_age(age_years) -> float:
    """The one age rule of the CLI, the API and Blender: a finite number of years within AGE_LIMITS_YEARS."""
    lo, hi = AGE_LIMITS_YEARS
    try:
        age = float(age_years)
        shown = f"{age:g}"
    except (TypeError, ValueError):
        age, shown = math.nan, repr(age_years)
    if not (math.isfinite(age) and lo <= age <= hi):
        raise ShapeError(
            f"age {shown} years is outside {lo:g}-{hi:g}: give a number of years in that range "
            f"(trained on {AGE_MIN:g}-{AGE_MAX:g}; other ages extrapolate)"
        )
    return age
