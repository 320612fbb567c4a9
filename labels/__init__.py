"""labels: the function taxonomy and annotated parts (paper 4.1).

``load_part(path)`` reads a palette-painted mesh or mesh + ``.labels.json`` sidecar,
``save_part(part, path)`` writes both, ``check_part(part)`` lists what breaks the
sanity and functional-consistency rules of the part's family.
"""

from labels.consistency import Finding, check_part
from labels.part import Hole, Part, Region
from labels.partio import load_part, save_part

__all__ = ["Finding", "Hole", "Part", "Region", "check_part", "load_part", "save_part"]
