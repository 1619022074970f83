"""Regression benchmarks: speed ratios and learning scores checked against a committed baseline.

The fast part (``test_speed.py``) runs in CI after the tests; the slow part (``test_quality.py``)
trains every learner on the quick budget and is run by hand. ``compare.py`` judges a
pytest-benchmark JSON file against ``baseline.json``. docs/ci.md has the commands.
"""
