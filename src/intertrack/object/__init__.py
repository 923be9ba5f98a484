"""Object stage: visibility, TOPNet rotations, canonical shape + per-frame pose optimisation."""
