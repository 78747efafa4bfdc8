"""Seeing skills: per-skill videos, x-y trace plots, training curves and an offline HTML report."""
