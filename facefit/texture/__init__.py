"""Full-head textures (paper section 6): the cylindrical parameterisation of the generic head
(cylinder.py), vertex binding with cap and hair removal (binding.py), texel filling (fill.py), the
textured head's files (export.py), the mean texture of a database (mean.py), the ear textures
(ears.py, Eq. 16-19) and morphing (morph.py)."""
