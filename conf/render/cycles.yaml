# RGB from Blender's Cycles path tracer (install: make cycles); depth, masks, xyz, normals and GT still
# come from our renderer, byte for byte as under render=default. Our renderer's own RGB is discarded,
# so its shadow rays are switched off. Options: factory.cycles.CyclesConfig.
backend: cycles
shadows: false
visib_delta: 0.005
cycles:
  samples: 8
  adaptive_threshold: 0.05
  denoiser: oidn
  denoise_quality: fast
  max_bounces: 2
  device: auto
  threads: 0
