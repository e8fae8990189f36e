"""Scene I/O: what comes in. LERF-OVS/COLMAP scenes (`lerf`) and ScanNet-style scenes (`scannet`), undistortion,
label files, PLY, camera axis conventions (`axes`), and the pre-flight check of a scene folder before any
stage runs."""
