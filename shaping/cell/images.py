"""Drake camera images as numpy arrays, and PNG files: shared by the
controller (perception, the camera's model), the simulation and the tools."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def rgb_array(image) -> np.ndarray:
    """(h, w, 3) uint8 RGB from a Drake ImageRgba8U."""
    return np.array(image.data, copy=True)[:, :, :3]


def depth_array(image) -> np.ndarray:
    """(h, w) float32 depth [m], inf/0 where nothing was seen, from ImageDepth32F."""
    return np.array(image.data, copy=True)[:, :, 0]


def save_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
