"""The SDVAE detail model: networks, training, the latent prior, checkpoints, fast decoding."""

AGE_MIN, AGE_MAX = 16.0, 68.0  # the trained age range in years; codes normalise it to [-1, 1]
