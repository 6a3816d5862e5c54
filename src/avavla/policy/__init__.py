from avavla.policy.normalize import Normalizer
from avavla.policy.policy import AVAPolicy

__all__ = ["AVAPolicy", "Normalizer"]
