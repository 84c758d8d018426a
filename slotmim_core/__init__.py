"""The layer the three packages share (named after the distribution, ``slotmim-data``, so it clashes with nothing
on PyPI): one rule to find a catalog, one strict TOML loader, one atomic-write helper, one way to say that an
optional extra is missing, and the simulators (``slotmim_core.robots``) that both the builder (demonstrations)
and the evaluations (rollouts) drive. Nothing here imports ``builders``, ``slotmim`` or ``evals``.
"""
