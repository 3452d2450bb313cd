"""Object library: the ``ObjectModel`` type, loaders, mesh preparation, built-in sets."""
from factory.objects.model import ModelInfo, ObjectModel, diameter
from factory.objects.prepare import MeshError, MeshReport, PrepareOptions

__all__ = ["ModelInfo", "ObjectModel", "diameter", "MeshError", "MeshReport", "PrepareOptions"]
