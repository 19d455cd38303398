"""DiffuMatch engine: zero-shot dense shape correspondence (DiffuMatch, ICCV 2025).

Plain Python + torch + numpy/scipy; no Blender. Data flows one way:
mesh arrays -> :func:`prepare_shape` -> :func:`match` -> outputs.
"""
from .mesh import MeshError, clean_mesh, load_mesh
from .pipeline import Cancelled, Correspondence, MatchSettings, match, p2p_on_input_meshes
from .spectral import PreparedShape, prepare_file, prepare_shape

__version__ = "0.1.0"

__all__ = [
    "Cancelled", "Correspondence", "MatchSettings", "MeshError", "PreparedShape", "clean_mesh",
    "load_mesh", "match", "p2p_on_input_meshes", "prepare_file", "prepare_shape",
]
