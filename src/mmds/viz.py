"""Pictures of multi-modal observations: every stream as an RGB image, and contact sheets.

``to_rgb`` turns one stream of one frame into (H, W, 3) uint8 by its modality (from the
stream spec, never from the channel count): depth through a perceptual colour map over
``[0, depth_max]``, segmentation ids through a fixed palette, events as red (ON) / blue (OFF).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mmds.spec import StreamSpec


def _cmap(name: str):
    import matplotlib

    return matplotlib.colormaps[name]


def depth_to_rgb(depth: np.ndarray, depth_max: float) -> np.ndarray:
    """Metric depth (H, W) -> turbo-coloured uint8 (H, W, 3); 0 (invalid / masked) is black."""
    x = np.clip(depth / max(depth_max, 1e-6), 0.0, 1.0)
    img = (_cmap("turbo")(x)[..., :3] * 255).astype(np.uint8)
    img[depth <= 0] = 0
    return img


def segmentation_to_rgb(seg: np.ndarray) -> np.ndarray:
    """Geom ids (H, W) -> palette colours; background (-1) is black."""
    palette = (_cmap("tab20")(np.arange(20))[:, :3] * 255).astype(np.uint8)
    img = palette[np.mod(seg, 20)]
    img[seg < 0] = 0
    return img


def events_to_rgb(tensor: np.ndarray) -> np.ndarray:
    """Voxel grid (B, H, W) or event frame (2, H, W) -> red ON / blue OFF on white."""
    if tensor.shape[0] == 2:
        on, off = tensor[0], tensor[1]
    else:
        total = tensor.sum(axis=0)
        on, off = np.maximum(total, 0), np.maximum(-total, 0)
    scale = max(float(np.percentile(np.maximum(on, off), 99)), 1.0)
    on, off = np.clip(on / scale, 0, 1), np.clip(off / scale, 0, 1)
    img = np.ones(on.shape + (3,), dtype=np.float32)
    img[..., 1] -= np.maximum(on, off)
    img[..., 2] -= on
    img[..., 0] -= off
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def to_rgb(stream: StreamSpec, value: np.ndarray) -> np.ndarray | None:
    """One frame of an image-like stream as (H, W, 3) uint8; None for vector streams."""
    if stream.modality == "rgb":
        return value
    if stream.modality == "depth":
        return depth_to_rgb(value, stream.normaliser.get("max", float(np.max(value)) or 1.0))
    if stream.modality == "segmentation":
        return segmentation_to_rgb(value)
    if stream.modality == "events":
        return events_to_rgb(value)
    return None


def contact_sheet(
    frames: Sequence[dict],
    streams: Sequence[StreamSpec],
    path: str | Path,
    times: Sequence[float] | None = None,
    title: str = "",
) -> Path:
    """Write a PNG grid: one row per frame, one column per image stream."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [s for s in streams if s.modality in ("rgb", "depth", "segmentation", "events")]
    rows = len(frames)
    fig, axes = plt.subplots(rows, len(cols), figsize=(1.9 * len(cols), 1.9 * rows + 0.4), squeeze=False)
    for r, frame in enumerate(frames):
        for c, s in enumerate(cols):
            ax = axes[r][c]
            ax.imshow(to_rgb(s, frame[s.key]), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(s.key, fontsize=7)
            if c == 0 and times is not None:
                ax.set_ylabel(f"t={times[r]:.2f}s", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
