"""An annotated part: a mesh in metres whose every vertex carries a function and a region.

See CONTRACTS.md ("Annotated part"). A hole is empty space: its ``action`` region has
no vertices, it is defined by the ``action_assist`` ring around it (``parent``) and by
its :class:`Hole` (centre = the action point). Vertices on a boundary between labels
are duplicated, so every face has one label.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from funcbin.labels import taxonomy


@dataclass
class Hole:
    """A bore in the part frame, metres: ``centre`` (3,) mid-thickness, ``axis`` (3,) unit."""

    centre: np.ndarray
    axis: np.ndarray
    diameter_m: float
    depth_m: float

    def __post_init__(self):
        self.centre = np.asarray(self.centre, dtype=np.float64).reshape(3)
        a = np.asarray(self.axis, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(a))
        if not n > 0:
            raise ValueError("hole axis must be a non-zero vector")
        self.axis = a / n
        self.diameter_m = float(self.diameter_m)
        self.depth_m = float(self.depth_m)

    def to_dict(self) -> dict:
        return {
            "centre": [float(v) for v in self.centre],
            "axis": [float(v) for v in self.axis],
            "diameter_m": self.diameter_m,
            "depth_m": self.depth_m,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Hole:
        return cls(d["centre"], d["axis"], d["diameter_m"], d["depth_m"])

    def allclose(self, other: Hole, atol: float = 1e-6) -> bool:
        return (
            np.allclose(self.centre, other.centre, atol=atol)
            and np.allclose(self.axis, other.axis, atol=atol)
            and abs(self.diameter_m - other.diameter_m) <= atol
            and abs(self.depth_m - other.depth_m) <= atol
        )


@dataclass
class Region:
    """One functional region of a part; ``id`` indexes ``Part.regions``."""

    id: int
    name: str
    function: str
    region_class: str | None = None
    hole: Hole | None = None
    parent: int | None = None

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "name": self.name,
            "function": self.function,
            "region_class": self.region_class,
            "hole": self.hole.to_dict() if self.hole is not None else None,
            "parent": self.parent,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Region:
        hole = d.get("hole")
        return cls(
            id=int(d["id"]),
            name=str(d["name"]),
            function=str(d["function"]),
            region_class=d.get("region_class"),
            hole=Hole.from_dict(hole) if hole is not None else None,
            parent=None if d.get("parent") is None else int(d["parent"]),
        )

    @property
    def category(self) -> str:
        """The taxonomy category name (function refined by region class)."""
        return taxonomy.category_name(self.function, self.region_class)


@dataclass
class Part:
    """A labelled part. ``mesh`` is a ``trimesh.Trimesh`` in metres in the part frame.

    ``vertex_function`` (V,) uint8 function ids (taxonomy), ``vertex_region`` (V,) int32
    region ids; ``regions[i].id == i``.
    """

    name: str
    family: str
    mesh: object  # trimesh.Trimesh (kept untyped so importing labels stays light)
    vertex_function: np.ndarray
    vertex_region: np.ndarray
    regions: list[Region]
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.vertex_function = np.asarray(self.vertex_function, dtype=np.uint8)
        self.vertex_region = np.asarray(self.vertex_region, dtype=np.int32)

    @property
    def face_function(self) -> np.ndarray:
        """(F,) uint8: the majority function id of each face's three vertices."""
        return _face_majority(self.vertex_function, np.asarray(self.mesh.faces))

    @property
    def face_region(self) -> np.ndarray:
        """(F,) int32: the majority region id of each face's three vertices."""
        return _face_majority(self.vertex_region, np.asarray(self.mesh.faces))

    def region(self, name: str) -> Region:
        """The region called ``name``; KeyError lists the names."""
        for r in self.regions:
            if r.name == name:
                return r
        raise KeyError(f"part {self.name!r} has no region {name!r}; regions: {', '.join(r.name for r in self.regions)}")

    def category_id(self, region: Region) -> int:
        """COCO function category id of ``region`` within this part's family."""
        return taxonomy.category_id(self.family, region.function, region.region_class)

    @property
    def holes(self) -> list[Region]:
        """The hole ``action`` regions (no vertices, a ``Hole`` and a parent ring)."""
        return [r for r in self.regions if r.function == "action" and r.hole is not None and r.parent is not None]

    def region_vertex_counts(self) -> np.ndarray:
        """(R,) number of vertices in each region."""
        return np.bincount(self.vertex_region[self.vertex_region >= 0], minlength=len(self.regions))


def _face_majority(vertex_values: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) the value two or three of a face's vertices share, else its first vertex's."""
    if len(faces) == 0:
        return vertex_values[:0].copy()
    v = vertex_values[faces]
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    return np.where((a == b) | (a == c), a, np.where(b == c, b, a))
