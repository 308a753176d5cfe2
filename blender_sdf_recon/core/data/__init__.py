"""Shape collections (generated families, imported folders) and the reference shapes."""
