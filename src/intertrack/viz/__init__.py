"""Visualisation: overlay videos and rerun recordings of tracking results."""
