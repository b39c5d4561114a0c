"""Batch reconstruction: fusion, PIFu, temporal fusion, metrics, jobs. Reads takes only through ``capture``."""
