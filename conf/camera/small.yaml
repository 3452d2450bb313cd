# Quick looks and tests: 160 x 120, 3 views.
width: 160
height: 120
fx: 150.0
fy: 150.0
n_views: 3
