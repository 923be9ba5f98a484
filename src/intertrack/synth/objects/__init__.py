"""Category-level object shapes in one canonical frame: real meshes, procedural ones, user meshes."""
