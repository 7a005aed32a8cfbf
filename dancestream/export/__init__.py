"""Exports and pictures of a store: PLY/CSV voxels, BVH skeleton, OBJ/glTF meshes, the sheet
and plots (OpenCV), free-viewpoint renders and MP4s. Modules are imported on use."""
