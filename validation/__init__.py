"""Validation of epi_scatter against Mitsuba 3: ground truth, metrics, reports."""
