"""LeRobot policy plugin for the aml-g3t example policy (policy type ``"aml_g3t"``).

LeRobot (0.4.4 and later) imports every installed distribution named ``lerobot_policy_*`` when
it starts; importing this package registers :class:`AMLG3TConfig` under ``"aml_g3t"``, and
LeRobot finds :class:`AMLG3TPolicy` and :func:`make_aml_g3t_pre_post_processors` by its naming
convention (``configuration_`` -> ``modeling_`` / ``processor_``). Then::

    lerobot-train --policy.type=aml_g3t --dataset.repo_id=local/NAME --dataset.root=DIR

trains :class:`examples.policies.multiview.modeling.MultiViewVLAPolicy` on a LeRobot data set,
and ``lerobot-eval`` / ``make_policy(cfg)`` with ``--policy.path=CHECKPOINT`` acts with it.
The example policy lives in the aml-g3t repository (``examples/``), so the repository's root
must be importable (run from a clone, or set ``PYTHONPATH`` to it).
"""

try:
    import lerobot  # noqa: F401
except ImportError as err:  # pragma: no cover - the plugin is useless without LeRobot
    raise ImportError("lerobot_policy_aml_g3t needs LeRobot: pip install 'lerobot>=0.4.4'") from err

from .configuration_aml_g3t import AMLG3TConfig
from .modeling_aml_g3t import AMLG3TPolicy
from .processor_aml_g3t import make_aml_g3t_pre_post_processors

__all__ = ["AMLG3TConfig", "AMLG3TPolicy", "make_aml_g3t_pre_post_processors"]
