"""One training loop for all three stages (``loop.Trainer``) and safetensors checkpoints."""

from himem.train.seed import seed_everything

__all__ = ["seed_everything"]
