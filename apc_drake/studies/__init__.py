"""Studies of many runs: the impedance sweep (and Monte Carlo), built on ``run()``."""
