"""Files: point clouds and meshes, trained decoders and shape spaces, caches; the one atomic
writer and the output locks."""
