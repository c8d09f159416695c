"""Experiment scripts that reproduce the paper's figures and tables."""
