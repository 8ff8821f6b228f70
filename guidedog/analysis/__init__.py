"""Analysis: the comparison study (runner, seed-level statistics, the thesis's figures, report).

Layer: the top library layer; it may import training, algorithms, logging and envs, and nothing imports it but
recipes and the command line. (Per-run training plots live in :mod:`guidedog.training.plots`.)"""
