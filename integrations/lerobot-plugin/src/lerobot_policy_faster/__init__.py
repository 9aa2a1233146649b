"""Registers FASTER's LeRobot policy types ``faster_pi05`` and ``faster_smolvla`` (imported by every
LeRobot command: ``lerobot.utils.import_utils.register_third_party_plugins``). The configs, the
policies and their processors are in ``faster.integrations.lerobot`` (``configuration_faster``,
``modeling_faster``, ``processor_faster``), where LeRobot's naming convention finds them. Also the
env type ``faster_so101`` (``faster.integrations.lerobot.so101``: LeRobot's SO-101 pick-place for
lerobot-eval; this module is its gym id's namespace)."""

from faster.integrations.lerobot.configuration_faster import FasterPI05Config, FasterSmolVLAConfig
from faster.integrations.lerobot.so101 import FasterSO101Env

__all__ = ["FasterPI05Config", "FasterSmolVLAConfig", "FasterSO101Env"]
