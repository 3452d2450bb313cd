# 640 x 480 RGB-D-like intrinsics, 25 views per scene on a shell around the box.
width: 640
height: 480
n_views: 25
