"""Collections on disk, owned by no simulator.

* :mod:`.collection`: episode files and the manifest, the resumable job runner of the collectors;
* :mod:`.chunks`: normalisation statistics, :class:`~.chunks.Normalizer` and the action-chunk data
  set :class:`~.chunks.ChunkDataset`;
* :mod:`.tokenizer`: the instruction tokenizer;
* :mod:`.splits`: the train / validation / test rule for layouts and placements;
* :mod:`.lerobot`: LeRobotDataset v3 import and export.
"""
