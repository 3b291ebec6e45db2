"""The SDVAE detail model: networks, training, the latent prior, checkpoints, fast decoding."""

AGE_MIN, AGE_MAX = 16.0, 68.0  # the trained age range in years; codes normalise it to [-1, 1]


def normalise_age(age_years):
    """Age in years -> [-1, 1] over the trained range [16, 68] (linear; extrapolates outside); numpy or torch."""
    return (age_years - AGE_MIN) / (AGE_MAX - AGE_MIN) * 2.0 - 1.0
