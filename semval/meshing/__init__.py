"""Surfaces from the clouds: Poisson and Delaunay meshes of a run's stages and their scores.

The names here are read by the rule files too (workflow/rules/common.smk), without importing
Open3D."""

MESHERS: tuple[str, ...] = ("poisson", "delaunay")
MESH_STAGES: tuple[str, ...] = ("raw", "validated")
FUSED_STAGE = "fused"  # the dense MVS cloud, meshed where the dense rule runs


def mesh_stages(dense: bool = False) -> tuple[str, ...]:
    return (*MESH_STAGES, FUSED_STAGE) if dense else MESH_STAGES


def mesh_file_names(dense: bool = False) -> dict[str, str]:
    """Output name -> file name under a run's mesh/ folder, one per stage and mesher."""
    return {f"{stage}_{mesher}": f"{stage}-{mesher}.ply" for stage in mesh_stages(dense) for mesher in MESHERS}
