"""The multi-view VLA policy of the paper, composed from ``aml``, ``g3t``, ``fusion``, ``geometry``.

* :mod:`.configuration`: :class:`~.configuration.PolicyConfig`, the one place its options live;
* :mod:`.modeling`: :class:`~.modeling.MultiViewVLAPolicy` (LeRobot's policy API);
* its encoders: :mod:`.semantic` (and :mod:`.semantic_hf`, Qwen-VL), :mod:`.encoders` (the
  frozen depth encoder and image autoencoder) and :mod:`.synthesizer` (the view synthesiser).

Their training loops are in :mod:`examples.train` (:mod:`examples.train.pretrain` for the frozen
priors).
"""

from examples.policies.multiview.configuration import TINY_POLICY, PolicyConfig
from examples.policies.multiview.modeling import MultiViewVLAPolicy

__all__ = ["TINY_POLICY", "MultiViewVLAPolicy", "PolicyConfig"]
