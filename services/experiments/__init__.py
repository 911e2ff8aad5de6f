"""The experiments: the paper's results, pooling, changing goals, robustness, chaining.

Each experiment is one module with a docstring (its first line is the help), ``FULL`` and
``QUICK`` budgets, ``add_arguments(parser)`` (optional) and ``run(ctx) -> dict``; the
dispatcher (:mod:`slearn.services.experiments.cli`) gives every one of them ``--quick``, ``--seed``,
``--moves``, ``--minutes`` and ``--out``, and writes ``result.json`` and the plot into the
run folder. Shared pieces (seeded training, measured phases at a fixed p, plots) are in
:mod:`slearn.services.experiments.common`.
"""
