"""The SDVAE detail model: networks, training, the latent prior, checkpoints, fast decoding."""
