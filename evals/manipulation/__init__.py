"""Behaviour cloning with attentive probing on simulated robot suites (the paper's manipulation protocol,
Sec. 4 / appendix, "remaining details follow hu2023pre").

    frozen encoder -> all output tokens -> pooling head (Voltron's MAP block, or one-query attention)
                   -> hu2023pre's MLP (LayerNorm, 512-256-128, ReLU, tanh) -> action
                   (no proprioception, no augmentation; one decision every action_repeat env steps)

The suites (Meta-World, Franka Kitchen) live in :mod:`slotmim_core.robots`; this package is suite-agnostic.
Modules, one stage each:

* :mod:`.demos`     the demonstrations of a demo catalog, per task (``read_demos``), the suites to evaluate
                    and their catalogs (``load_suite_demos``), and building a missing catalog;
* :mod:`.frames`    the frame codec demo frames and rollout frames share (the build's JPEG settings, the resize);
* :mod:`.features`  encoder tokens of every demo frame, computed once and cached on disk;
* :mod:`.policy`    the pooling heads (``map``, ``mha``) and MLPs (``hu``, ``plain``);
* :mod:`.rollout`   evaluation episodes in parallel worker processes on the policy's clock, success rules;
* :mod:`.train`     the loop: behaviour cloning, evaluation every ``eval_every`` steps, best evaluation = score,
                    one result JSON per (encoder, task, seed), carrying its protocol fields;
* :mod:`.experts`   the scripted experts' success rates on the evaluation episodes;
* :mod:`.robot_objectness`  the VOC Jaccard on demo frames against MuJoCo's segmentation of the objects;
* :mod:`.presets`   ``paper`` and ``cpu-smoke`` (``evals/presets/manipulation-*.toml``);
* :mod:`.cli`       the ``slotmim-eval manipulation`` sub-app (``experts``) and ``robot-objectness``.

docs/manipulation.md describes the protocol (a table: hu2023pre / paper / here / why), the rules and the costs.
"""
