"""Evaluations of frozen encoders (the ``slotmim-eval`` CLI, :mod:`evals.cli`).

One stage, one module: :mod:`evals.encoders` (spec -> frozen encoder registry), :mod:`evals.voc` (Pascal VOC
reader), :mod:`evals.objectness` (Jaccard of attention/prototype maps, K̄), :mod:`evals.catalogs` (images from
built catalogs), :mod:`evals.knn` (weighted k-NN), :mod:`evals.pictures` (map grids, prototype segments),
:mod:`evals.results` (the result JSON schema) and :mod:`evals.report` (tables and the objectness scatter).
Meta-World behaviour cloning lives in :mod:`evals.manipulation`. Usage: docs/evals.md.
"""
