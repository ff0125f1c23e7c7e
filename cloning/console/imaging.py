"""The console's pictures: sensor images as false-colour PNG data URLs.

The page shows the controller's range and reflectance images (`emu_mjx.sensors.Frame`)
through fixed colour scales, each frame as PNG data URLs inside one JSON reply, and a
colour bar per scale. PNG is encoded with the standard library (zlib), so no image
library is needed; the colour tables come from matplotlib's colormaps.
"""

from __future__ import annotations

import base64
import struct
import zlib

import numpy as np

__all__ = [
    "RANGE_SHOWN",
    "RANGE_COLOURS",
    "REFLECTANCE_SHOWN",
    "REFLECTANCE_COLOURS",
    "png_bytes",
    "colour_table",
    "false_colour",
    "data_url",
    "legend",
    "range_png",
    "reflectance_png",
]

RANGE_SHOWN = (0.3, 2.0)  # m, ends of the range false-colour scale
RANGE_COLOURS = "turbo"
REFLECTANCE_SHOWN = (0.0, 1.0)  # ends of the reflectance false-colour scale
REFLECTANCE_COLOURS = "magma"


def png_bytes(rgb: np.ndarray) -> bytes:
    """Encode an (H, W, 3) uint8 image as PNG (stdlib zlib; no image library needed)."""
    rgb = np.ascontiguousarray(rgb, np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"png_bytes: expected an (H, W, 3) uint8 image, got shape {rgb.shape}")
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def colour_table(cmap: str) -> np.ndarray:
    """(256, 3) uint8 colour table of the matplotlib colormap named cmap."""
    import matplotlib

    return (matplotlib.colormaps[cmap](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)


def false_colour(a, lo: float, hi: float, cmap: str, invalid=(0, 0, 0)) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 through cmap over [lo, hi]; NaN -> invalid colour."""
    a = np.asarray(a, np.float64)
    idx = np.clip(np.round((np.nan_to_num(a, nan=lo) - lo) / (hi - lo) * 255), 0, 255).astype(np.int64)
    rgb = colour_table(cmap)[idx]
    rgb[~np.isfinite(a)] = invalid
    return rgb


def data_url(rgb: np.ndarray) -> str:
    """An (H, W, 3) uint8 image as a data: URL (PNG), so a frame is one JSON response."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(rgb)).decode("ascii")


def legend(cmap: str) -> str:
    """A 256 x 12 colour bar of cmap as a data: URL."""
    return data_url(np.repeat(colour_table(cmap)[None], 12, axis=0))


def range_png(range_m) -> str:
    """(H, W) range image, m (NaN = no return) -> PNG data URL over RANGE_SHOWN; no return is black."""
    return data_url(false_colour(range_m, *RANGE_SHOWN, RANGE_COLOURS))


def reflectance_png(reflectance) -> str:
    """(H, W) reflectance image, 0..1 -> PNG data URL over REFLECTANCE_SHOWN."""
    return data_url(false_colour(reflectance, *REFLECTANCE_SHOWN, REFLECTANCE_COLOURS))
