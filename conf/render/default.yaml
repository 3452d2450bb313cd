# Lambert + Blinn-Phong, 1-3 point lights with hard shadows, BOP'20 PBR visibility delta (5 mm).
shadows: true
shadow_step: 3  # shadow rays on every 3rd row/column, the rest only where those disagree; 1 = a ray per pixel
visib_delta: 0.005
