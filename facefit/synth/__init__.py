"""Simulated scan database: MakeHuman population, albedo/cap/hair painting, cylindrical scanner, make-db."""
from facefit.deferred_imports import lazy_exports

# population (numpy, the MakeHuman targets) on first use: reading the [synth] configuration
# section (synth/config.py) is every command's start, the population is not
__getattr__, __dir__, __all__ = lazy_exports(__name__, {"population": ("sample_subject", "sample_subjects",
                                                                       "subject_base_vertices")})
