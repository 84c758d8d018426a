"""SlotMIM pre-training (CVPR 2025, Sec. 4) from catalogs: `slotmim-train`, see docs/training.md.

Evaluation code loads teachers with `slotmim.teacher.load_teacher`.
"""
