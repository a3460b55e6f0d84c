"""Torch networks of the high-level policies, plugged into rsl-rl by ``class_name``.

* :mod:`dqwarp.models.pointnet`: the PointNet object encoder, its self-supervised pretraining and the stored
  per-object features (``assets_usd/object_features/``).
* :mod:`dqwarp.models.gfm`: the Grasp Fusion Module and the pose conversions it needs.
* :mod:`dqwarp.models.teacher`: the privileged teacher's actor and critic (``GFMTeacher``) and their rsl-rl configs.
* :mod:`dqwarp.models.dsm`: the vision student, dual-stream temporal transformer (``DSMStudent``).
* :mod:`dqwarp.models.cnn_gru`: VBC's CNN + GRU student, the baseline (``CNNGRUStudent``).

The submodules import torch; this package module imports nothing, so ``import dqwarp.models`` stays cheap.
"""
