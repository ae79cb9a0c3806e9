"""Workflows over the API: datasets, training, DAgger, evaluation, reproduce, report."""
