"""``python -m examples.train``: the command line of :func:`examples.train.trainer.main`."""

from examples.train.trainer import main

if __name__ == "__main__":
    main()
