"""Reference maps and 6-DoF localization. `colmap` is the only module of the project that imports pycolmap."""
