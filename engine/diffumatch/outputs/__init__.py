"""Correspondence outputs: precise maps, attribute transfer, ARAP reconstruction, large meshes.

* :mod:`.precise` - target vertex -> (source triangle, barycentric coordinates).
* :mod:`.transfer` - per-vertex values, vertex groups, per-corner values, seam-aware UVs.
* :mod:`.arap` - the target deformed into the source's pose (ARAP with a data term).
* :mod:`.proxy` - matching meshes above a vertex budget through decimated proxies.
"""
from .arap import arap_reconstruct, arap_reconstruct_input
from .precise import PreciseMap, precise_map
from .proxy import LargeMatch, match_large
from .transfer import (InputMesh, PolygonLayout, seam_stretch_fraction, transfer_corner_values,
                       transfer_corner_values_input, transfer_uvs, transfer_uvs_input, transfer_vertex_groups,
                       transfer_vertex_groups_input, transfer_vertex_values, transfer_vertex_values_input)

__all__ = [
    "InputMesh", "LargeMatch", "PolygonLayout", "PreciseMap", "arap_reconstruct", "arap_reconstruct_input", "match_large", "precise_map",
    "seam_stretch_fraction", "transfer_corner_values", "transfer_corner_values_input", "transfer_uvs",
    "transfer_uvs_input", "transfer_vertex_groups", "transfer_vertex_groups_input", "transfer_vertex_values",
    "transfer_vertex_values_input",
]
