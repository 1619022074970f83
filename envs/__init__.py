"""Environments: the batched offloading env core and the scenarios built on it."""
