"""Experiment presets (TOML), shipped as a package so `pip install .` carries them."""
