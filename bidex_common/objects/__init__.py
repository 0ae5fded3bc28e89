"""The BiDex object library: 170 procedural household objects plus user meshes.

>>> from bidex_common.objects import list_objects, load_object
>>> [o.id for o in list_objects("novel")][:2]
['lamp/000', 'lamp/001']
>>> pot = load_object("pot/007")          # doctest: +SKIP
>>> mug = load_object("mug.obj", extent=0.3)  # doctest: +SKIP
"""

from .asset import (
    NUM_SURFACE_POINTS,
    SPLITS,
    ObjectAsset,
    ObjectError,
    ObjectInfo,
    UnknownObjectError,
)
from .library import (
    GENERATOR_VERSION,
    OBJECT_SETS,
    all_ids,
    build_all,
    build_object,
    generate_manifest,
    list_objects,
    load_object,
    write_manifest,
)

__all__ = [
    "GENERATOR_VERSION",
    "NUM_SURFACE_POINTS",
    "OBJECT_SETS",
    "SPLITS",
    "ObjectAsset",
    "ObjectError",
    "ObjectInfo",
    "UnknownObjectError",
    "all_ids",
    "build_all",
    "build_object",
    "generate_manifest",
    "list_objects",
    "load_object",
    "write_manifest",
]
