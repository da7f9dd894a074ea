"""The pixel grid of a map (pure). Lengths in m, in the site's own x, y coordinates.

Pixel (i, j), i along x (0..NX-1) and j along y (0..NY-1), is centred at
origin + ((i + 1/2) LX/NX, (j + 1/2) LY/NY). Pixels are taken in raster order,
index k = j * NX + i; 2-D maps are NY x NX arrays (rows = y).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """NX x NY pixels over LX x LY (m) from `origin` (x0, y0) in m."""

    nx: int
    ny: int
    lx: float
    ly: float
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.nx < 1 or self.ny < 1:
            raise ValueError(f"grid {self.nx}x{self.ny}: both sizes must be >= 1")
        if not (self.lx > 0 and self.ly > 0):
            raise ValueError(f"map size {self.lx}x{self.ly} m: both lengths must be > 0")

    @property
    def n(self) -> int:
        """Number of pixels."""
        return self.nx * self.ny

    @property
    def pitch(self) -> tuple[float, float]:
        """Pixel size (m) along x and y."""
        return self.lx / self.nx, self.ly / self.ny

    def ij(self, k: int) -> tuple[int, int]:
        """(i, j) of pixel index k (raster order)."""
        return k % self.nx, k // self.nx

    def centre(self, k: int) -> tuple[float, float]:
        """Centre (x, y) in m of pixel index k."""
        i, j = self.ij(k)
        return (self.origin[0] + (i + 0.5) * self.lx / self.nx,
                self.origin[1] + (j + 0.5) * self.ly / self.ny)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(X, Y), each NY x NX, pixel centres in m."""
        x = self.origin[0] + (np.arange(self.nx) + 0.5) * self.lx / self.nx
        y = self.origin[1] + (np.arange(self.ny) + 0.5) * self.ly / self.ny
        return np.meshgrid(x, y)

    def as_dict(self) -> dict:
        return {"nx": self.nx, "ny": self.ny, "lx": self.lx, "ly": self.ly,
                "origin": list(self.origin)}

    @classmethod
    def from_dict(cls, d: dict) -> Grid:
        return cls(int(d["nx"]), int(d["ny"]), float(d["lx"]), float(d["ly"]),
                   (float(d["origin"][0]), float(d["origin"][1])))


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_grid(text: str) -> tuple[int, int]:
    """'NXxNY' -> (NX, NY), e.g. '32x32'."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"--grid wants NXxNY (e.g. 32x32), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_size(text: str) -> tuple[float, float]:
    """'LX[xLY]' in m -> (LX, LY), e.g. '10e-6' or '10e-6x5e-6'."""
    m = re.fullmatch(rf"\s*({_NUM})\s*(?:[xX]\s*({_NUM}))?\s*", text)
    if not m:
        raise ValueError(f"--size wants LX[xLY] in m (e.g. 10e-6x10e-6), got {text!r}")
    lx = float(m.group(1))
    return lx, float(m.group(2)) if m.group(2) else lx


def parse_origin(text: str) -> tuple[float, float]:
    """'X,Y' in m -> (X, Y)."""
    m = re.fullmatch(rf"\s*({_NUM})\s*,\s*({_NUM})\s*", text)
    if not m:
        raise ValueError(f"--origin wants X,Y in m (e.g. 0,0), got {text!r}")
    return float(m.group(1)), float(m.group(2))
