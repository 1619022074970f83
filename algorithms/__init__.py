"""Learning algorithms, registered through the ``offbench.algorithms`` entry points."""
