"""The rectilinear grid: origin, spacing and shape, and index helpers.

Nodes are ``origin + spacing * (i, j, k)`` for ``0 <= i < shape[0]`` etc.  Flat
indices are C-order (``k`` fastest), as ``numpy.ravel_multi_index`` gives them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    origin: tuple[float, float, float]
    spacing: float
    shape: tuple[int, int, int]

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.shape))

    def node_coordinates(self, flat_index: np.ndarray) -> np.ndarray:
        """(n, 3) coordinates of the nodes with the given flat indices."""
        ijk = np.stack(np.unravel_index(np.asarray(flat_index), self.shape), axis=1)
        return np.asarray(self.origin) + self.spacing * ijk

    def to_dict(self) -> dict:
        return {"origin": [float(v) for v in self.origin], "spacing": float(self.spacing), "shape": [int(v) for v in self.shape]}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(tuple(float(v) for v in d["origin"]), float(d["spacing"]), tuple(int(v) for v in d["shape"]))
