"""Instrument interfaces (``base``) and backends: ``sim`` (virtual AFM), ``ni``, ``visa``."""
