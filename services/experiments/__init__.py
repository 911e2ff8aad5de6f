"""The experiments: the paper's results, pooling, changing goals, robustness, chaining.

Each experiment is one module with a docstring (its first line is the help), ``FULL`` and
``QUICK`` budgets, ``add_arguments(parser)`` (optional) and ``run(ctx) -> dict``; the
dispatcher (:mod:`slearn.services.experiments.cli`) gives every one of them ``--quick``, ``--seed``,
``--seeds``, ``--jobs``, ``--moves``, ``--minutes``, ``--settings`` and ``--out``, and writes
``result.json`` and the plot into the run folder. With several seeds
(:mod:`slearn.services.experiments.seeds`) an optional ``SUMMARY`` names the figures to give
the median and range of, and an optional ``aggregate(out, doc)`` adds the experiment's own
files (Fig. 4: every seed's curve). Shared pieces (seeded training, measured phases at a fixed p, plots) are in
:mod:`slearn.services.experiments.common`.
"""
