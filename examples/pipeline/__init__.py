"""The main job: collect demonstrations, pre-train the frozen encoders, train, export, evaluate.

``python -m examples.pipeline`` (the README's first command) runs, on 2 CPU cores and with no
downloads, one stage after another:

1. **collect**: scripted-expert demonstrations on the default tasks
   (``examples.envs.metaworld.collect``);
2. **prepare**: normalisation statistics and tokenizer, the frozen encoders (the depth ViT as
   VGGT stand-in, the image autoencoder as VAE stand-in), their features cached per frame
   (:mod:`examples.pipeline.prepare`);
3. **train**: ``examples.train`` on ``--device`` for ``--steps`` (data-parallel over ``--nproc``
   processes, one per GPU on CUDA) or a ``--minutes`` budget, resuming from the newest intact
   checkpoint;
4. **export**: ``RUN/policy`` from the final checkpoint, EMA weights when EMA was on
   (:func:`examples.train.export.export_policy`);
5. **evaluate**: closed loop on layouts never seen in training (``examples.eval.metaworld``), with
   the per-task table, JSON and GIFs in ``RUN/eval``;
6. **report**: ``RUN/report.json``.

Every stage skips work already done in ``--data`` / ``--run``
(:mod:`examples.pipeline.stages`), so a killed main job is restarted with the same command.
"""

from examples.pipeline.cli import build_parser, main
from examples.pipeline.prepare import prepare

__all__ = ["build_parser", "main", "prepare"]
