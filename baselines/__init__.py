"""Baseline policies and the hindsight oracle."""
