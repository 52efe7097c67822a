"""Measures: ASR, BTP and episode scores (evaluation), pathologies (later)."""
