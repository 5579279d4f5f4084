"""``python -m examples.pipeline``: the main job (see :mod:`examples.pipeline`)."""

from examples.pipeline.cli import main

main()
