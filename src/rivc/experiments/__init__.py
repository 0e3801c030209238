"""Experiments of the paper: method comparison (more to come: bit sweep, agreement study)."""
