"""avavla: AVA-VLA latent-reasoning vision-language-action policies with RL denoising and early exit."""

from avavla.config import AVAConfig

__version__ = "0.1.0"
__all__ = ["AVAConfig", "__version__"]
