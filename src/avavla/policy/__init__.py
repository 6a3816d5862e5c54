from avavla.policy.cot import CoTPolicy
from avavla.policy.normalize import Normalizer
from avavla.policy.policy import AVAPolicy, policy_class

__all__ = ["AVAPolicy", "CoTPolicy", "Normalizer", "policy_class"]
