"""Saving rendered frames (``(H, W, 3)`` uint8 arrays) as PNG and GIF with Pillow."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

# pygame (used by mpe2's renderer) must not try to open a window on a headless machine.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

#: mpe2's render rate (``SimpleEnv.metadata["render_fps"]``).
DEFAULT_FPS = 10


def _to_image(frame: np.ndarray) -> Image.Image:
    array = np.asarray(frame)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 frame, got {array.shape} {array.dtype}")
    return Image.fromarray(array, mode="RGB")


def save_png(frame: np.ndarray, path: str | Path) -> Path:
    """Write one frame as a PNG file and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _to_image(frame).save(path, format="PNG")
    return path


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = DEFAULT_FPS) -> Path:
    """Write frames as a looping animated GIF at ``fps`` frames per second; return its path."""
    if not frames:
        raise ValueError("save_gif needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [_to_image(f) for f in frames]
    duration_ms = round(1000.0 / fps)
    images[0].save(
        path, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0
    )
    return path
