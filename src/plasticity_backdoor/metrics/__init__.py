"""Measures: ASR, BTP and episode scores (evaluation); the actor's pathologies and their in-training monitor."""
