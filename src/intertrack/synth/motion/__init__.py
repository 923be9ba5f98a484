"""Interaction motions: scripted phases per category family, then the paper's interaction optimisation."""
