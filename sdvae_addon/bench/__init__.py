"""Benchmarks that print figures (JSON): `python -m sdvae_addon bench NAME --json`."""
