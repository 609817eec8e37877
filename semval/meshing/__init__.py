"""Surfaces from the clouds: Poisson and Delaunay meshes of a run's stages and their scores.

The names here are read by the rule file too (workflow/rules/meshing.smk), without importing
Open3D."""

MESHERS: tuple[str, ...] = ("poisson", "delaunay")
MESH_STAGES: tuple[str, ...] = ("raw", "validated")


def mesh_file_names() -> dict[str, str]:
    """Output name -> file name under a run's mesh/ folder, one per stage and mesher."""
    return {f"{stage}_{mesher}": f"{stage}-{mesher}.ply" for stage in MESH_STAGES for mesher in MESHERS}
