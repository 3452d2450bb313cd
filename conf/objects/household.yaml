# The embedded set: seven procedural household objects (thesis §3.1) at real sizes.
source: household
target_vertices: 3000
