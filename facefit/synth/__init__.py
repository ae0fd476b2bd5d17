"""Simulated scan database: MakeHuman population, albedo/cap/hair painting, cylindrical scanner, make-db."""
import importlib

__all__ = ["sample_subject", "sample_subjects", "subject_base_vertices"]


def __getattr__(name: str):
    # population (numpy, the MakeHuman targets) on first use: reading the [synth] configuration
    # section (synth/config.py) is every command's start, the population is not
    if name in __all__:
        value = getattr(importlib.import_module(f"{__name__}.population"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
