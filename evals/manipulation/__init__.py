"""Meta-World behaviour cloning with attentive probing (the paper's manipulation protocol, Sec. 4 / appendix).

    frozen encoder -> all output tokens -> one learnable query, multi-head attention pooling
                   -> MLP 512-256-128 (ReLU) -> action          (no proprioception, no augmentation)

Modules, one stage each:

* :mod:`.demos`    the demonstrations of a ``metaworld-demos`` catalog, per task, and the frame codec that
                   demo frames and rollout frames share (the build's JPEG settings, then the resize);
* :mod:`.features` encoder tokens of every demo frame, computed once and cached on disk;
* :mod:`.policy`   the attentive-pooling policy;
* :mod:`.rollout`  evaluation episodes in parallel worker processes, success rules;
* :mod:`.train`    the loop: behaviour cloning, evaluation every ``eval_every`` steps, best evaluation = score,
                   one result JSON per (encoder, task, seed);
* :mod:`.presets`  ``paper`` and ``cpu-smoke`` (``evals/presets/manipulation-*.toml``);
* :mod:`.cli`      ``slotmim-eval manipulation`` and ``slotmim-eval robot-objectness``.

docs/manipulation.md describes the protocol, the success rule and the costs.
"""
