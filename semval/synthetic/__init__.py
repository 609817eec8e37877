"""Built-in synthetic doppelganger scene: a square lined with facades, rendered by ray casting.

The scene exists to reproduce the failure the workflow validates against: with
``duplicate_facades`` the opposite facades (and the ground) are 180-degree copies of each
other, so SIFT matches join the two sides and COLMAP folds the square. A configurable number
of distinguishing objects (tree, shop sign, parked car, graffiti) stands on one side only, so
a correct reconstruction stays possible in principle, as in a real square.

Everything is rendered with Open3D's ``RaycastingScene``: per pixel we find the hit surface,
look up its material (facade texture, ground texture, object texture, sky) and its
Cityscapes trainId. Outputs: JPEG images, label PNGs, the ground-truth cameras as a COLMAP
text model with the same image names, and the ground-truth static mesh as PLY.

Modules: ``textures`` (facade, ground and object textures), ``scene`` (the options and
the square's geometry and materials), ``render`` (cameras, ray casting, the written scene).
"""
