"""Policies built from the library's layers; :mod:`examples.policies.multiview` is the paper's."""
