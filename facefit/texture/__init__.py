"""Textures: the full-head cylindrical texture, ear textures (Eq. 16-19) and morphing."""
