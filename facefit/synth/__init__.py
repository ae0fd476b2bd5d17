"""Simulated scan database: MakeHuman population, albedo/cap/hair painting, cylindrical scanner, make-db."""
from .population import sample_subject, sample_subjects, subject_base_vertices

__all__ = ["sample_subject", "sample_subjects", "subject_base_vertices"]
