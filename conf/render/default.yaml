# Lambert + Blinn-Phong, 1-3 point lights with hard shadows, BOP'20 PBR visibility delta (5 mm).
shadows: true
visib_delta: 0.005
