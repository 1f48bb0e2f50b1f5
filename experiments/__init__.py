"""Experiments: scripts reproducing the seed papers' tables and figures, one script each."""
