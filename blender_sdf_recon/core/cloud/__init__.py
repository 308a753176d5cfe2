"""The point cloud before any field: cleaning (duplicates, outliers), normals (estimation,
orientation, repair), neighbour queries."""
