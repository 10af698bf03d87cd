"""Research experiments on top of corridor: the data regimes and the Table 6.3 runs of thesis chapter 6.

``regimes.toml`` (the recipes: each regime's rollout, each experiment's runs), ``recipes`` (reading
them), ``runner`` (train and evaluate every run, resumable; one small JSON result per run),
``stats`` (bootstrap intervals, paired permutation tests) and ``report`` (tables and plots built
from the result files alone). Only the CLI imports this package; it imports training, workers
and datasets, never services.
"""
