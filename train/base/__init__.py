"""drivelog.train.base: the ground floor of ``train``: what a training run is and where its files live.

:mod:`.run_config` (a run's config and its sim, stream and actor sources), :mod:`.seeds` (training and
held-out seed ranges), :mod:`.checkpoints` (a run's checkpoints, its claim on its name, ``--resume``),
:mod:`.iterations` (the ``train_iterations`` table). It imports nothing of ``train`` but :mod:`..core`;
``sources``, ``evaluation``, ``offline`` and the trainer stand on it.
"""
