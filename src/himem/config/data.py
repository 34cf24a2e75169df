"""Data section: which store, which cameras, window length, image size."""

from __future__ import annotations

from dataclasses import dataclass, field

from himem.config.base import check


@dataclass
class DataConfig:
    store: str = ""  # path to a himem episode store (set by the CLI or the quickstart)
    cameras: list[str] = field(default_factory=lambda: ["front", "wrist"])  # views used, in this order (V)
    image_size: int = 64  # frames are resized to image_size x image_size if the store differs
    chunk: int = 8  # K: action / latent chunk length predicted per step
    window: int = 32  # steps per training window in Stage III (memory needs long windows); 0 = whole episodes
    in_memory: bool = True  # load the whole store into RAM (fast on small CPU datasets)
    val_fraction: float = 0.1  # fraction of episodes held out for validation metrics
    num_workers: int = 0  # DataLoader worker processes (0 = main process; best on 2 cores with in_memory)
    # training-time image augmentation (himem.data.augment), one draw per sequence and view; all 0 = off. Stage II's
    # policy pretraining and Stage III only (not the grounding warmup, not Stage I, never at inference)
    aug_shift: int = 0  # random shift: pad by this many pixels (edge replicated), crop back at a random offset
    aug_brightness: float = 0.0  # x * U[1 - b, 1 + b]
    aug_contrast: float = 0.0  # mean luma + (x - mean) * U[1 - c, 1 + c]
    aug_saturation: float = 0.0  # luma + (x - luma) * U[1 - s, 1 + s]
    aug_hue: float = 0.0  # chroma rotated by U[-h, h] turns of the colour wheel

    def __post_init__(self):
        check(len(self.cameras) >= 1, "data.cameras", "need at least one camera, e.g. data.cameras=front,wrist")
        check(len(set(self.cameras)) == len(self.cameras), "data.cameras", f"duplicate camera in {self.cameras}")
        check(16 <= self.image_size <= 1024, "data.image_size", f"expected 16..1024, got {self.image_size}")
        check(self.chunk >= 1, "data.chunk", f"K must be >= 1, got {self.chunk}")
        check(self.window >= 0, "data.window", f"expected >= 0 (0 = whole episodes), got {self.window}")
        check(0.0 <= self.val_fraction < 1.0, "data.val_fraction", f"expected in [0, 1), got {self.val_fraction}")
        check(self.num_workers >= 0, "data.num_workers", f"expected >= 0, got {self.num_workers}")
        check(0 <= self.aug_shift <= self.image_size // 4, "data.aug_shift",
              f"expected 0..{self.image_size // 4} pixels (a quarter of data.image_size={self.image_size}), got {self.aug_shift}")
        for name in ("brightness", "contrast", "saturation"):
            v = getattr(self, f"aug_{name}")
            check(0.0 <= v < 1.0, f"data.aug_{name}", f"expected in [0, 1) (a factor U[1 - x, 1 + x]), got {v}")
        check(0.0 <= self.aug_hue <= 0.5, "data.aug_hue", f"expected in [0, 0.5] turns, got {self.aug_hue}")
