"""The paper's geometries as parameterised gmsh scripts (installed as fesph_fenicsx.meshes)."""
