"""The built-in synthetic doppelganger square: textures, scene geometry, rendering."""
