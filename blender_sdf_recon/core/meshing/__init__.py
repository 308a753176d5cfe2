"""From a field to a mesh: the grid, its job budget (resolution, memory), marching cubes (dense
and adaptive), the Mesh type and its distances."""
