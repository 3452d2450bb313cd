"""Pure computation for poseforge: meshes, deformation, physics, cameras, rendering, GT.

Every stage takes numpy arrays, a small config dataclass and (where it draws anything) a
``numpy.random.Generator``; nothing here touches Ray, zarr or Hydra.
"""
