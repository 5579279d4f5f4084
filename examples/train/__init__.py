"""Training: one trainer, the frozen priors' pre-training, checkpoints, schedule and export.

* :mod:`.trainer`: :class:`~.trainer.Trainer` and :class:`~.trainer.TrainConfig` (``python -m
  examples.train``), single process or DDP under ``torchrun``;
* :mod:`.pretrain`: the pre-training loops of the frozen priors;
* :mod:`.features`: the cached frozen features of a training set; :mod:`.run_inputs`: the run
  folder's inputs; :mod:`.run_lock`: one trainer per run folder;
* :mod:`.checkpoint`, :mod:`.schedule`, :mod:`.export`.

Importing the package imports none of them (so ``python -m examples.train`` runs its module once).
"""
