"""Tools around datasets: export-images, 3D scenes (trimesh), the demo."""
